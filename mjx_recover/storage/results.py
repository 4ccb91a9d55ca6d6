"""The results folder: choosing it safely and writing its files atomically.

Impure host-side code. Every file is written to a temporary name in the same folder
and renamed into place, so a kill never leaves a half-written ``summary.json``.
"""

from __future__ import annotations

import datetime
import io
import json
import os
import pathlib
import tempfile

import numpy as np

_UMASK = os.umask(0)
os.umask(_UMASK)
SUMMARY = "summary.json"
RUN = "run.json"  # what was asked for (a RunSpec); --resume reads it
INTACT = "intact.npz"


class ResultsError(ValueError):
  """A results folder that cannot be used; the message says why."""


def choose_folder(out: str | None, experiment: str, overwrite: bool, root: str = "results",
                  create: bool = True) -> pathlib.Path:
  """The folder to write into, refusing one that already holds results.

  Args:
    out: the folder asked for; None for a fresh ``results/<time>-<experiment>``.
    experiment: name used in the default folder name.
    overwrite: allow an ``out`` that already has files in it.
    root: parent of default folders.
    create: make the folder (False: only check that it could be used).
  """
  if out is None:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = pathlib.Path(root) / f"{stamp}-{experiment}"
    path, n = base, 1
    while path.exists():
      n += 1
      path = base.with_name(f"{base.name}-{n}")
  else:
    path = pathlib.Path(out)
    if path.exists() and not path.is_dir():
      raise ResultsError(f"--out {path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
      raise ResultsError(f"--out {path} already holds results; pass --overwrite to replace them "
                         "or choose another folder")
  if not create:
    return path
  try:
    path.mkdir(parents=True, exist_ok=True)
  except OSError as e:
    raise ResultsError(f"cannot make results folder {path}: {e.strerror or e}") from e
  if not os.access(path, os.W_OK):
    raise ResultsError(f"results folder {path} is not writable")
  return path


def write_bytes(path: pathlib.Path, data: bytes) -> None:
  """Writes ``data`` to ``path`` atomically (temporary file, fsync, rename): a failed write
  (a full or read-only disk) leaves what ``path`` held and raises :class:`ResultsError`."""
  path = pathlib.Path(path)
  try:
    _write_atomically(path, data)
  except OSError as e:
    raise ResultsError(f"cannot write {path}: {e.strerror or e}") from e


def _write_atomically(path: pathlib.Path, data: bytes) -> None:
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
  try:
    os.fchmod(fd, 0o666 & ~_UMASK)  # as open() would have made it, not mkstemp's 0600
    with os.fdopen(fd, "wb") as f:
      f.write(data)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise


def write_text(path: pathlib.Path, text: str) -> None:
  write_bytes(path, text.encode())


def write_json(path: pathlib.Path, obj) -> None:
  write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def write_npz(path: pathlib.Path, **arrays) -> None:
  buf = io.BytesIO()
  np.savez(buf, **arrays)
  write_bytes(path, buf.getvalue())


def plain(obj):
  """``obj`` as it reads back from JSON (tuples as lists, numpy as Python numbers)."""
  return json.loads(json.dumps(obj, default=_json_default))


def read_json(path: pathlib.Path):
  return json.loads(pathlib.Path(path).read_text())


def _json_default(x):
  if isinstance(x, np.generic):
    return x.item()
  if isinstance(x, np.ndarray):
    return x.tolist()
  if isinstance(x, pathlib.Path):
    return str(x)
  raise TypeError(f"cannot write {type(x).__name__} to JSON")
