"""Entry point: ``python -m mjx_recover.run``; see :mod:`mjx_recover.cli`."""

import sys

if __name__ == "__main__":  # not in the C MuJoCo pool's workers, which import this module too
  from mjx_recover.cli import main
  sys.exit(main())
