"""Checkpoints of an evolution with orbax: save every N generations, resume the latest.

A checkpoint holds everything the generation loop needs to continue bit for bit:
populations, fitnesses, PRNG key data, the statistics so far and the counters, plus a
JSON sidecar with the generation, the experiment's config and what it compares
against (the baseline trajectory is in the arrays). Orbax writes each step into a
temporary folder and renames it when complete, so a kill mid-write leaves no step that
looks finished; a step that still cannot be read (a disk error, a truncated file, a
missing commit marker) is moved aside into ``checkpoints/unreadable/<phase>/<step>``
with a one-line warning, and the newest readable step before it is used. Nothing is
deleted, and the generations after it are computed and saved again normally.

Arrays are restored onto the local devices of the machine that resumes (an abstract
target tree with this process's sharding), so a checkpoint written on a GPU resumes
on a CPU-only machine and the other way round. Host-side, impure.
"""

from __future__ import annotations

import logging
import pathlib
import shutil
import sys
import warnings
from typing import NamedTuple, Optional

import jax
import numpy as np
from tqdm import tqdm

from mjx_recover.storage import results as rs

FOLDER = "checkpoints"
DEFAULT_EVERY = 10  # generations between checkpoints
DEFAULT_KEEP = 3
COUNTERS = ("generation", "env_steps")  # kept in the JSON sidecar, not among the arrays
UNREADABLE = "unreadable"  # checkpoints/unreadable/<phase>/<step>: steps set aside on resume
COMMIT_MARKER = "commit_success.txt"  # orbax writes it into a step folder last


class CheckpointError(ValueError):
  """No usable checkpoint; the message says why."""


class _Unreadable(Exception):
  """A checkpoint step that cannot be read; the message is a one-line reason."""


def _quiet_failed_reads() -> None:
  """Drops the one error a failed orbax read leaves behind, nothing else.

  When tensorstore fails to read a corrupt array, orbax's restore raises, and a
  callback of the failed read fires into the event loop that restore has closed (during
  the failing restore or after it): Python prints that ``RuntimeError('Event loop is closed')`` as an unraisable
  exception, a traceback in the middle of the run's output. It is harmless (the step is
  already set aside), so this hook drops exactly that error and passes every other one
  to the hook that was there before.
  """
  previous = sys.unraisablehook
  if getattr(previous, "_mjx_recover_quiet", False):
    return

  def hook(unraisable):
    e = unraisable.exc_value
    if not (isinstance(e, RuntimeError) and str(e) == "Event loop is closed"):
      previous(unraisable)

  hook._mjx_recover_quiet = True
  sys.unraisablehook = hook


def _reason(e: Exception, limit: int = 160) -> str:
  """The first line of an exception, shortened: tensorstore's carry whole array specs."""
  line = (str(e).strip().splitlines() or [""])[0]
  return f"{type(e).__name__}: {line[:limit]}{'...' if len(line) > limit else ''}"


def has_steps(results: pathlib.Path) -> bool:
  """Whether a results folder holds any checkpoint step (set-aside ones do not count)."""
  root = pathlib.Path(results) / FOLDER
  return any(p for p in root.glob("*/*") if p.parent.name != UNREADABLE)


class Snapshot(NamedTuple):
  """The state of an evolution after ``generation`` generations (host or device arrays)."""

  generation: int
  population: np.ndarray  # (S, R, P, G)
  fitness: np.ndarray  # (S, R, P)
  key_data: np.ndarray  # (S, R, ...) uint32, jax.random.key_data of the run keys
  initial_fitness: np.ndarray  # (S, R, P)
  best: np.ndarray  # (generations, S, R) history, zero after ``generation``
  mean: np.ndarray
  diverged: np.ndarray
  env_steps: int
  baseline: Optional[np.ndarray]  # (S, samples, 2) for recovery, None for the intact gait


class CMASnapshot(NamedTuple):
  """The state of a CMA-ES search (:mod:`mjx_recover.evolution.search`) after
  ``generation`` generations: every run's current distribution, paths, best and own
  generation count, and (``kept_*``) its best finished try so far, (S, R, ...)."""

  generation: int
  mean: np.ndarray  # (S, R, G)
  sigma: np.ndarray  # (S, R)
  cov: np.ndarray  # (S, R, G, G)
  path_c: np.ndarray  # (S, R, G)
  path_s: np.ndarray  # (S, R, G)
  best_genome: np.ndarray  # (S, R, G)
  best_fitness: np.ndarray  # (S, R)
  steps: np.ndarray  # (S, R) int32, the current try's own generations
  key_data: np.ndarray  # (S, R, ...) uint32
  kept_mean: np.ndarray
  kept_sigma: np.ndarray
  kept_cov: np.ndarray
  kept_path_c: np.ndarray
  kept_path_s: np.ndarray
  kept_best_genome: np.ndarray
  kept_best_fitness: np.ndarray
  kept_steps: np.ndarray
  kept_key_data: np.ndarray
  best: np.ndarray  # (generations, S, R) history, zero after ``generation``
  mean_fitness: np.ndarray
  diverged: np.ndarray
  env_steps: int
  baseline: Optional[np.ndarray]  # (S, samples, 2)


class RepertoireSnapshot(NamedTuple):
  """The MAP-Elites build (:func:`mjx_recover.evolution.repertoire.build`) after
  ``generation`` of its iterations: the archive, the key and the per-iteration history
  (zero after ``generation``)."""

  generation: int
  genomes: np.ndarray  # (C, G)
  fitness: np.ndarray  # (C,), -inf in empty cells
  descriptors: np.ndarray  # (C, D)
  key_data: np.ndarray  # uint32, jax.random.key_data of the build's key
  coverage: np.ndarray  # (iterations + 1,)
  best: np.ndarray  # (iterations + 1,)
  env_steps: int


def _quiet_orbax():
  logging.getLogger("absl").setLevel(logging.ERROR)
  for name in ("orbax", "orbax.checkpoint"):
    logging.getLogger(name).setLevel(logging.ERROR)


class Checkpoints:
  """The checkpoints of one evolution phase, in ``<results>/checkpoints/<phase>/<generation>``.

  Args:
    results: the results folder.
    phase: "intact" or "recovery".
    meta: JSON-able description saved beside every step and checked on restore (the
      config and the scenarios), as it reads back from JSON (a tuple as a list); a
      checkpoint whose meta differs is refused.
    every: generations between checkpoints (the final generation is always saved).
    keep: how many of the latest checkpoints to keep.
  """

  def __init__(self, results: pathlib.Path, phase: str, meta: dict, every: int = DEFAULT_EVERY,
               keep: int = DEFAULT_KEEP):
    import orbax.checkpoint as ocp
    _quiet_orbax()
    if every < 1:
      raise ValueError(f"checkpoint interval must be at least 1 generation, got {every}")
    self.ocp = ocp
    self.path = (pathlib.Path(results) / FOLDER / phase).absolute()
    self.phase, self.meta, self.every = phase, rs.plain(meta), every
    self.manager = ocp.CheckpointManager(
        self.path, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                                        enable_async_checkpointing=False))

  def steps(self) -> list[int]:
    return sorted(self.manager.all_steps())

  def save(self, snap: Snapshot | CMASnapshot | RepertoireSnapshot) -> None:
    ocp = self.ocp
    tree = {k: np.asarray(v) for k, v in snap._asdict().items() if k not in COUNTERS and v is not None}
    counters = {"generation": snap.generation, "env_steps": int(snap.env_steps)}
    self.manager.save(snap.generation, args=ocp.args.Composite(
        state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave({**self.meta, **counters})),
        force=True)
    self.manager.wait_until_finished()

  def latest(self, like, sharding=None):
    """The newest readable checkpoint, of ``like``'s type, shapes and dtypes.

    Newer steps that cannot be read are moved aside (:meth:`set_aside`) with one
    warning line, so that the run saves those generations again.

    Returns None when there is none at all; raises CheckpointError when there are
    steps but none can be read (nothing is moved then), or when they belong to
    another experiment.
    """
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    _quiet_failed_reads()  # before any read: a failed one can report while it fails
    unreadable = {}  # step -> why, newest first
    for step in reversed(self.steps()):
      try:
        snap = self._read(step, like, sharding)
      except _Unreadable as e:
        unreadable[step] = str(e)
        continue
      if unreadable:
        moved = self.set_aside(list(unreadable))
        why = "; ".join(f"step {k}: {v}" for k, v in unreadable.items())
        # tqdm.write: a line of its own under a progress bar that is already drawn.
        tqdm.write(f"warning: {self.phase} checkpoint unreadable, moved to {moved} ({why}); "
                   f"resuming from step {step}", file=sys.stderr)
      return snap
    if unreadable:
      step, why = next(iter(unreadable.items()))
      raise CheckpointError(f"no readable checkpoint in {self.path} (step {step}: {why})")
    return None

  def _read(self, step: int, like, sharding):
    """Step ``step``; raises _Unreadable with a one-line reason, CheckpointError if foreign."""
    ocp = self.ocp
    if not (self.path / str(step) / COMMIT_MARKER).exists():
      raise _Unreadable(f"no {COMMIT_MARKER}: its write did not finish")
    try:
      meta = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:  # noqa: BLE001 - any unreadable step falls back to an older one
      raise _Unreadable(_reason(e)) from None
    meta = dict(meta)
    counters = {k: meta.pop(k, None) for k in COUNTERS}
    if meta != self.meta:
      diff = sorted(k for k in set(meta) | set(self.meta) if meta.get(k) != self.meta.get(k))
      why = " (the robot's files or its physics changed since)" if "robot" in diff else ""
      raise CheckpointError(f"checkpoint {self.path / str(step)} belongs to another experiment "
                            f"(differs in {', '.join(diff)}){why}")
    abstract = {}
    for k, v in like._asdict().items():
      if k not in COUNTERS and v is not None:
        abstract[k] = jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=sharding)
    try:
      with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        state = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract)))["state"]
    except Exception as e:  # noqa: BLE001
      raise _Unreadable(_reason(e)) from None
    return type(like)(**{**dict.fromkeys(like._fields), **state, "generation": step,
                         "env_steps": int(counters["env_steps"])})

  def set_aside(self, steps: list[int]) -> pathlib.Path:
    """Moves these step folders into ``checkpoints/unreadable/<phase>/``; returns that folder.

    A step already set aside before keeps its folder; the new one gets a suffix. Only
    process 0 moves (the others see the result); orbax then forgets the steps.
    """
    aside = self.path.parent / UNREADABLE / self.phase
    if jax.process_index() == 0:
      aside.mkdir(parents=True, exist_ok=True)
      for step in steps:
        target, n = aside / str(step), 1
        while target.exists():
          target, n = aside / f"{step}.{n}", n + 1
        shutil.move(str(self.path / str(step)), str(target))
    self.manager.reload()
    return aside

  def close(self):
    self.manager.close()
