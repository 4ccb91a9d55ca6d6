"""Compiled MJX programs kept across processes, so a warm start skips tracing too.

JAX's persistent compilation cache (on in the CLI, see ``cli.setup_compilation_cache``)
skips XLA's compilation of a program it has seen, but not the Python tracing and
lowering that produce the program: for the MJX step that is ~5 s a program on a 2-core
CPU, and most of a ~20 s warm start on a GPU host. So each program is also stored, once
traced, as a serialized :class:`jax.export.Exported` (with its output tree). A later
process with the same key deserializes it, lowers the stored StableHLO (a fraction of a
second) and compiles it, which the persistent cache then answers.

The key hashes everything a program depends on: its name, static arguments, argument
tree, shapes and dtypes; the compiled C model itself (``mj_saveModel`` bytes, so changed
solver options count) and the robot description; the settings; the source of every
module of this package; the versions of jax, jaxlib, mujoco and mujoco-mjx; the devices;
``XLA_FLAGS`` and the JAX flags that change numerics. The store is
``<JAX cache folder>/mjx_recover_programs``, used only while JAX's persistent cache is on
(so ``--no-compile-cache`` and ``MJX_RECOVER_NO_CACHE=1`` turn both off) and flatbuffers
(jax.export's serializer) is installed, and only for programs on one device of one
process (sharded programs are traced as before).
Host-side, impure.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import pickle
import re
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_recover.storage import results

SUBFOLDER = "mjx_recover_programs"
_PACKAGE = pathlib.Path(__file__).resolve().parents[1]


def folder() -> Optional[pathlib.Path]:
  """Where programs are stored, or None while JAX's persistent cache is off."""
  base = jax.config.jax_compilation_cache_dir
  if not base or not jax.config.jax_enable_compilation_cache:
    return None
  try:
    import flatbuffers  # noqa: F401 - jax.export's serialization needs it
  except ImportError:
    return None
  return pathlib.Path(base) / SUBFOLDER


def model_digest(model: mujoco.MjModel) -> bytes:
  """A hash of the whole compiled model, options included."""
  buffer = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
  mujoco.mj_saveModel(model, None, buffer)
  return hashlib.sha256(buffer.tobytes()).digest()


def identity(model: mujoco.MjModel, description: bytes, settings: dict, kind: str) -> bytes:
  """A hash of what an evaluator's programs close over, and of this environment."""
  return hashlib.sha256(b"".join([model_digest(model), description, kind.encode(),
                                  json.dumps(settings, sort_keys=True).encode(),
                                  environment_digest()])).digest()


def environment_digest() -> bytes:
  """A hash of this package's source, the versions and the devices programs are built for."""
  from importlib import metadata
  h = hashlib.sha256()
  for path in sorted(_PACKAGE.rglob("*.py")):
    h.update(path.relative_to(_PACKAGE).as_posix().encode() + path.read_bytes())
  devices = jax.devices()
  h.update(json.dumps({
      "jax": jax.__version__, "jaxlib": metadata.version("jaxlib"), "mujoco": mujoco.__version__,
      "mujoco_mjx": metadata.version("mujoco-mjx"), "platform": devices[0].platform,
      "device_kind": devices[0].device_kind, "devices": len(devices), "processes": jax.process_count(),
      "xla_flags": os.environ.get("XLA_FLAGS", ""), "x64": jax.config.jax_enable_x64,
      "matmul_precision": str(jax.config.jax_default_matmul_precision)}).encode())
  return h.digest()


def _avals(leaves) -> list[jax.ShapeDtypeStruct]:
  return [jax.ShapeDtypeStruct(x.shape, x.dtype) if hasattr(x, "dtype")
          else jax.ShapeDtypeStruct((), jnp.asarray(x).dtype) for x in leaves]


def program_key(name: str, identity: bytes, static: dict, in_tree, avals) -> str:
  # MJX's Data keeps static numpy arrays in its tree, printed with their addresses; they
  # derive from the model, which ``identity`` covers, so the addresses are dropped.
  tree = re.sub(r" at 0x[0-9a-fA-F]+", "", str(in_tree))
  h = hashlib.sha256(identity)
  h.update(repr((name, sorted(static.items()), tree, [(a.shape, str(a.dtype)) for a in avals])).encode())
  return h.hexdigest()


class FlatExecutable:
  """A compiled exported program, called with the pytrees the original took."""

  def __init__(self, compiled, in_tree, out_tree, avals):
    self.compiled, self.in_tree, self.out_tree, self.avals = compiled, in_tree, out_tree, avals

  def __call__(self, *args) -> Any:
    leaves, tree = jax.tree.flatten(args)
    if tree != self.in_tree:
      raise TypeError(f"program called with {tree}, compiled for {self.in_tree}")
    # Python scalars and weakly typed arrays become arrays of the traced dtype.
    leaves = [x if isinstance(x, jax.Array) and x.dtype == a.dtype and not getattr(x, "weak_type", False)
              else jnp.asarray(x, dtype=a.dtype) for x, a in zip(leaves, self.avals)]
    return jax.tree.unflatten(self.out_tree, self.compiled(*leaves))


def compile_cached(name: str, fn: Callable, args: Sequence, static: dict, donate: Sequence[int],
                   identity: bytes) -> Optional[FlatExecutable]:
  """``fn(*args, **static)`` compiled from a stored program, stored first if new.

  Args:
    name: the program's name (part of the key).
    fn: the function (not jitted); ``donate`` are the positions of donated arguments.
    args: example arguments (arrays or ShapeDtypeStructs; trees of them).
    identity: hash of what ``fn`` closes over (model, settings; see the module docstring).

  Returns None when the store is off (the caller then compiles as usual).
  """
  store = folder()
  if store is None:
    return None
  leaves, in_tree = jax.tree.flatten(args)
  avals = _avals(leaves)
  path = store / f"{program_key(name, identity, static, in_tree, avals)}.jaxprogram"
  donated, start = [], 0  # the leaves of the donated arguments
  for position, arg in enumerate(args):
    count = len(jax.tree.leaves(arg))
    if position in donate:
      donated.extend(range(start, start + count))
    start += count
  exported = out_tree = None
  if path.exists():
    try:
      stored = pickle.loads(path.read_bytes())
      exported, out_tree = jax.export.deserialize(bytearray(stored["exported"])), stored["out_tree"]
    except Exception:  # noqa: BLE001 - an unreadable entry is traced again and replaced
      exported = None
  if exported is None:
    trees = []

    def flat(*xs):
      out = fn(*jax.tree.unflatten(in_tree, xs), **static)
      out_leaves, tree = jax.tree.flatten(out)
      trees.append(tree)
      return out_leaves

    exported = jax.export.export(jax.jit(flat))(*avals)
    out_tree = trees[0]
    store.mkdir(parents=True, exist_ok=True)
    results.write_bytes(path, pickle.dumps({"exported": exported.serialize(), "out_tree": out_tree}))
  compiled = jax.jit(exported.call, donate_argnums=tuple(donated)).lower(*avals).compile()
  return FlatExecutable(compiled, in_tree, out_tree, avals)
