"""mjx_recover: a four-legged robot that evolves a new controller after damage, in MJX."""

import contextlib as _contextlib
import ctypes.util as _ctypes_util
import io as _io
import os as _os
import sys as _sys

# Off-screen rendering (mjx_recover.render): mujoco picks its OpenGL backend when it is
# first imported; on a Linux machine without a display that has to be EGL, where libEGL
# exists (without it, asking for EGL would break `import mujoco` itself).
if (_sys.platform.startswith("linux") and not _os.environ.get("DISPLAY")
    and _ctypes_util.find_library("EGL")):
  _os.environ.setdefault("MUJOCO_GL", "egl")

# mujoco.mjx prints "Failed to import warp" to stdout when the optional warp backend
# is absent; import it once here, quietly, so the CLI's output stays clean. Not in the
# C MuJoCo pool's workers (mjx_recover.sim.mujoco_backend), which never use it.
if not _os.environ.get("MJX_RECOVER_POOL_WORKER"):
  with _contextlib.redirect_stdout(_io.StringIO()):
    from mujoco import mjx as _mjx  # noqa: F401

__version__ = "0.1.0"


def load(folder):
  """A results folder made by ``python -m mjx_recover.run``: its config, summary, intact
  gait, Table 2 rows, arrays, and a replay of any saved controller
  (:class:`mjx_recover.folder.Results`)."""
  from mjx_recover.folder import load as _load
  return _load(folder)
