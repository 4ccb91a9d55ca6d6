"""Checkpoints of an evolution with orbax: save every N generations, resume the latest.

A checkpoint holds everything the generation loop needs to continue bit for bit:
populations, fitnesses, PRNG key data, the statistics so far and the counters, plus a
JSON sidecar with the generation, the experiment's config and what it compares
against (the baseline trajectory is in the arrays). Orbax writes each step into a
temporary folder and renames it when complete, so a kill mid-write leaves no step that
looks finished; a step that still cannot be read (a disk error, a file removed by
hand) is skipped with a warning and the one before it is used.

Arrays are restored onto the local devices of the machine that resumes (an abstract
target tree with this process's sharding), so a checkpoint written on a GPU resumes
on a CPU-only machine and the other way round. Host-side, impure.
"""

from __future__ import annotations

import logging
import pathlib
import sys
import warnings
from typing import NamedTuple, Optional

import jax
import numpy as np

FOLDER = "checkpoints"
DEFAULT_EVERY = 10  # generations between checkpoints
DEFAULT_KEEP = 3
COUNTERS = ("generation", "env_steps")  # kept in the JSON sidecar, not among the arrays


class CheckpointError(ValueError):
  """No usable checkpoint; the message says why."""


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
      config and the scenarios); a checkpoint whose meta differs is refused.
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
    self.phase, self.meta, self.every = phase, meta, every
    self.manager = ocp.CheckpointManager(
        self.path, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                                        enable_async_checkpointing=False))

  def steps(self) -> list[int]:
    return sorted(self.manager.all_steps())

  def save(self, snap: Snapshot) -> None:
    ocp = self.ocp
    tree = {k: np.asarray(v) for k, v in snap._asdict().items() if k not in COUNTERS and v is not None}
    counters = {"generation": snap.generation, "env_steps": int(snap.env_steps)}
    self.manager.save(snap.generation, args=ocp.args.Composite(
        state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave({**self.meta, **counters})),
        force=True)
    self.manager.wait_until_finished()

  def latest(self, like: Snapshot, sharding=None) -> Optional[Snapshot]:
    """The newest readable checkpoint, with the shapes and dtypes of ``like``.

    Returns None when there is none at all; raises CheckpointError when there are
    steps but none can be read, or when they belong to another experiment.
    """
    ocp = self.ocp
    steps = self.steps()
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    errors = []
    for step in reversed(steps):
      try:
        meta = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
      except Exception as e:  # noqa: BLE001 - any unreadable step falls back to an older one
        errors.append(f"step {step}: {type(e).__name__}: {e}")
        continue
      meta = dict(meta)
      counters = {k: meta.pop(k, None) for k in COUNTERS}
      if meta != self.meta:
        diff = sorted(k for k in set(meta) | set(self.meta) if meta.get(k) != self.meta.get(k))
        raise CheckpointError(f"checkpoint {self.path / str(step)} belongs to another experiment "
                              f"(differs in {', '.join(diff)})")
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
        errors.append(f"step {step}: {type(e).__name__}: {e}")
        continue
      if errors:
        print(f"warning: skipped unreadable checkpoint(s) in {self.path}: {'; '.join(errors)}",
              file=sys.stderr)
      return Snapshot(generation=step, env_steps=int(counters["env_steps"]),
                      baseline=state.pop("baseline", None), **state)
    if errors:
      raise CheckpointError(f"no readable checkpoint in {self.path} ({errors[0]})")
    return None

  def close(self):
    self.manager.close()
