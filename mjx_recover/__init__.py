"""mjx_recover: a four-legged robot that evolves a new controller after damage, in MJX."""

import ctypes.util as _ctypes_util
import os as _os
import sys as _sys

# Off-screen rendering (mjx_recover.render): mujoco picks its OpenGL backend when it is
# first imported; on a Linux machine without a display that has to be EGL, where libEGL
# exists (without it, asking for EGL would break `import mujoco` itself).
if (_sys.platform.startswith("linux") and not _os.environ.get("DISPLAY")
    and _ctypes_util.find_library("EGL")):
  _os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"


def load(folder):
  """A results folder made by ``python -m mjx_recover.run``: its config, summary, intact
  gait, Table 2 rows, arrays, and a replay of any saved controller
  (:class:`mjx_recover.folder.Results`)."""
  from mjx_recover.folder import load as _load
  return _load(folder)
