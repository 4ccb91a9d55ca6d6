"""mjx_recover: a four-legged robot that evolves a new controller after damage, in MJX."""

import contextlib as _contextlib
import io as _io

# mujoco.mjx prints "Failed to import warp" to stdout when the optional warp backend
# is absent; import it once here, quietly, so the CLI's output stays clean.
with _contextlib.redirect_stdout(_io.StringIO()):
  from mujoco import mjx as _mjx  # noqa: F401

__version__ = "0.1.0"
