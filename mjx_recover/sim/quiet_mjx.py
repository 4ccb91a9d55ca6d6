"""``mujoco.mjx``, imported quietly: it prints "Failed to import warp" to stdout when the
optional Warp backend is absent. Every module of the package that uses MJX imports it
from here (``from mjx_recover.sim.quiet_mjx import mjx``), so the first import, wherever
it happens, keeps the command line's output clean, and a process that never uses MJX (a
C MuJoCo pool worker) never imports it."""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
  from mujoco import mjx  # noqa: F401
