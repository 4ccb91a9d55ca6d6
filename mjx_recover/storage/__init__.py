"""Storage: results files, checkpoints, stored compiled programs, tables and figures."""
