"""What every experiment runs in: its results folder, progress, checkpoints and stop.

An experiment's ``run(ctx, ...)`` does its science and writes through ``ctx``, which
writes only on the primary process (the only one, or process 0 of several) and
atomically (:mod:`mjx_recover.storage.results`). The command line builds one with a
progress bar and a signal handler; a notebook may build one with no bar at all.
"""

from __future__ import annotations

import contextlib
import dataclasses
import pathlib
from typing import Callable, NamedTuple, Optional

from mjx_recover.config import Config
from mjx_recover.evolution.evolve import Interrupted
from mjx_recover.sim.robot import Robot
from mjx_recover.storage import checkpoint as ck
from mjx_recover.storage import results as rs


class Step(NamedTuple):
  """Progress of a loop that is not a GA's generations (the repertoire's iterations)."""

  done: int
  total: int
  text: str


def _no_bar(label: str, generations: int):
  """A progress callback that shows nothing."""
  del label, generations
  return lambda progress: None


@dataclasses.dataclass
class RunContext:
  """One run's folder and edges. Impure: its methods write files and print.

  Attributes:
    out: the results folder (created by the caller).
    primary: whether this process writes the results.
    bar: ``bar(label, total)`` -> a progress callback with an optional ``close()``;
      called with :class:`mjx_recover.evolution.evolve.Progress` (or, for loops that are
      not generations, with a :class:`Step`).
    stop: polled between chunks; true asks the run to checkpoint and stop.
    checkpoint_every: generations between checkpoints (None: the default).
    say: where lines for the user go (``print``).
  """

  out: pathlib.Path
  primary: bool = True
  bar: Callable = _no_bar
  stop: Optional[Callable[[], bool]] = None
  checkpoint_every: Optional[int] = None
  say: Callable[[str], None] = print

  @contextlib.contextmanager
  def progress(self, label: str, total: int):
    """A progress callback for one phase of ``total`` steps, closed when the phase ends."""
    callback = self.bar(label, total)
    try:
      yield callback
    finally:
      close = getattr(callback, "close", None)
      if close is not None:
        close()

  def checkpoints(self, phase: str, cfg: Config, robot: Robot, **meta) -> ck.Checkpoints:
    """The checkpoints of ``phase`` in this folder, checked against ``cfg``'s evolution
    settings, ``robot``'s fingerprint (its files and physics: a population evolved under
    other physics is refused) and ``meta`` (a run saved before a setting existed still
    resumes: a setting at its off value is left out)."""
    config = cfg.evolution_dict()
    if cfg.starts == 1:  # the start noise is unused
      del config["starts"], config["start_noise_deg"]
    for key, off in (("resample_starts", False), ("lock_noise_deg", 0.0), ("recovery_method", "ga"), ("cmaes_restarts", 0),
                     ("cmaes_restart_generations", 50), ("islands", ())):
      if config[key] == off:
        del config[key]
    return ck.Checkpoints(self.out, phase, {"phase": phase, "config": config, "robot": robot.fingerprint(), **meta},
                          every=self.checkpoint_every or ck.DEFAULT_EVERY)

  def kept(self, name: str, key: dict) -> Optional[dict]:
    """What :meth:`keep` stored under ``name`` with this ``key`` (None: nothing, or another
    key): a phase that keeps no checkpoint of its own need not run again on ``--resume``."""
    path = self.out / ck.FOLDER / f"{name}.json"
    try:
      stored = rs.read_json(path)
    except (OSError, ValueError):
      return None
    return stored.get("value") if stored.get("key") == rs.plain(key) else None

  def keep(self, name: str, key: dict, value: dict) -> None:
    """Stores a finished phase's ``value`` (JSON) in ``checkpoints/<name>.json`` for :meth:`kept`."""
    if self.primary:
      (self.out / ck.FOLDER).mkdir(parents=True, exist_ok=True)
      rs.write_json(self.out / ck.FOLDER / f"{name}.json", {"key": key, "value": value})

  def check_stop(self, phase: str, during: bool = False) -> None:
    """Between phases (or, ``during``, between the steps of a phase that keeps no
    checkpoint): raises :class:`Interrupted` if a stop was asked for (every phase before
    ``phase`` has finished and checkpointed)."""
    if self.stop is not None and self.stop():
      raise Interrupted(0, 0, during=phase) if during else Interrupted(0, 0, before=phase)

  def write_text(self, name: str, text: str) -> None:
    if self.primary:
      rs.write_text(self.out / name, text)

  def write_json(self, name: str, obj) -> None:
    if self.primary:
      rs.write_json(self.out / name, obj)

  def write_npz(self, name: str, **arrays) -> None:
    if self.primary:
      rs.write_npz(self.out / name, **arrays)

  def figure(self, draw: Callable, name: str, *args, **kwargs) -> None:
    """``draw(*args, path=out/name, **kwargs)`` on the primary process (a plot function
    of :mod:`mjx_recover.storage.plots`)."""
    if self.primary:
      draw(*args, path=self.out / name, **kwargs)

  def table(self, name: str, text: str) -> None:
    """Shows a table and writes it to ``name``."""
    self.say(text)
    self.write_text(name, text)
