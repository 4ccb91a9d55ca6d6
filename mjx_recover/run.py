"""Entry point: ``python -m mjx_recover.run``; see :mod:`mjx_recover.cli`."""

import sys

from mjx_recover.cli import main

if __name__ == "__main__":
  sys.exit(main())
