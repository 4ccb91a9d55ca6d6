"""What the user watches: the run's work per phase, its time left, the progress bar."""

from __future__ import annotations

import sys
import time

from mjx_recover.cli.runtime import primary
from mjx_recover.config import Config
from mjx_recover.evolution.evolve import evolution_rollouts
from mjx_recover.experiments.context import Step


class Work:
  """The run's work per phase (rollouts, env-steps), printed at start-up, and the
  estimate of when the whole run ends, from the rate of the chunk just done.

  On a CPU the time follows the env-steps. On an accelerator a batched program costs
  about the same at any batch (the step's latency bounds it: MJX-Warp on an H200 runs a
  step at batch 50 in 0.66 ms and at 2,000 in 1.1 ms), so there (``latency_bound``) the
  estimate counts batched episodes, ``rounds``, instead: one a generation, plus the
  initial population and the re-simulations.
  """

  def __init__(self, phases: dict[str, tuple[int, int]], rounds: dict[str, int] | None = None,
               latency_bound: bool = False):
    self.phases = phases  # label -> (rollouts, env-steps), in the order they run
    self.rounds = rounds or {k: 1 for k in phases}  # label -> batched episodes, one after another
    self.latency_bound = latency_bound

  @classmethod
  def of(cls, cfg: Config, physics_steps: int, evolve_intact: bool, recovery: str | None,
         scenarios: int, calibration: int | None, latency_bound: bool = False) -> Work:
    """Intact gait (if evolved), the paper's detection before and after recovery (unless
    ``calibration`` is None), and recovery."""
    phases, rounds = {}, {}
    if evolve_intact:
      phases["intact gait"] = evolution_rollouts(cfg, 1, cfg.runs) + 1  # + the best's re-simulation
      rounds["intact gait"] = cfg.generations + 2
    if recovery is not None and calibration is not None:
      phases["detection"], rounds["detection"] = 2 * (scenarios + calibration), 2
    if recovery is not None:
      phases[recovery] = evolution_rollouts(cfg, scenarios, cfg.recovery_runs) + scenarios * cfg.starts * (
          cfg.recovery_runs + 1)  # + the recovered and unadapted re-simulations from every start
      rounds[recovery] = cfg.generations + 3
    return cls({k: (n, n * physics_steps) for k, n in phases.items()}, rounds, latency_bound)

  def text(self) -> str:
    def steps(n):
      return f"{n / 1e6:,.1f} M" if n >= 1e6 else f"{n / 1e3:,.0f} k"

    parts = [f"{k} {n:,} rollouts ({steps(k_steps)} env-steps)" for k, (n, k_steps) in self.phases.items()]
    total = sum(k_steps for _, k_steps in self.phases.values())
    return f"work: {'; '.join(parts)}; total {steps(total)} env-steps"

  def left(self, label: str, fraction: float) -> float:
    """Env-steps still to run when phase ``label`` is ``fraction`` done."""
    labels = list(self.phases)
    if label not in self.phases:
      return 0.0
    i = labels.index(label)
    return self.phases[label][1] * (1 - fraction) + sum(self.phases[k][1] for k in labels[i + 1:])

  def seconds_left(self, label: str, fraction: float, steps_per_s: float) -> float:
    """Seconds the run still needs, phase ``label`` being ``fraction`` done at
    ``steps_per_s`` (env-steps; or, latency-bound, that phase's seconds per round)."""
    if not self.latency_bound or label not in self.phases:
      return self.left(label, fraction) / steps_per_s
    labels = list(self.phases)
    per_round = self.phases[label][1] / self.rounds[label] / steps_per_s
    later = sum(self.rounds[k] for k in labels[labels.index(label) + 1:])
    return per_round * (self.rounds[label] * (1 - fraction) + later)


def duration(seconds: float) -> str:
  """``1 h 05 min``, ``12 min``; ``1 min`` for anything under, ``0 min`` for nothing left."""
  if seconds <= 0:
    return "0 min"
  minutes = round(seconds / 60)
  return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{max(minutes, 1)} min"


class ProgressBar:
  """A tqdm bar on stderr showing generation, the best and mean of what the user reads
  elsewhere (distance along +X; for recovery the trajectory error, positive, lower is
  better), env-steps/s and, with the run's :class:`Work`, the time left for the whole run
  (printed once as a line after the phase's first chunk). A
  :class:`mjx_recover.experiments.context.Step` shows its own text instead."""

  def __init__(self, label: str, generations: int, work: Work | None = None):
    from tqdm import tqdm
    self.tqdm, self.label, self.work, self.told = tqdm, label, work, False
    self.bar = tqdm(total=generations, desc=label, unit="gen", file=sys.stderr, dynamic_ncols=True,
                    disable=not primary())

  def __call__(self, p):
    if isinstance(p, Step):
      self.bar.total, self.bar.unit, self.bar.n = p.total, "step", p.done
      self.bar.set_postfix_str(p.text)
      self.bar.refresh()
      return
    self.bar.n = p.generation
    eta = ""
    if self.work is not None and p.steps_per_s > 0:
      seconds = self.work.seconds_left(self.label, p.generation / p.generations, p.steps_per_s)
      eta = f" run left ~{duration(seconds)}"
      if not self.told and primary():
        self.told = True
        end = time.strftime("%H:%M", time.localtime(time.time() + seconds))
        rate = ("this chunk's seconds a generation, for every batched episode left" if self.work.latency_bound
                else f"this chunk's {p.steps_per_s:,.0f} env-steps/s")
        self.tqdm.write(f"{self.label}: the whole run should end at about {end} (in {duration(seconds)}, "
                        f"at {rate}; compilation not counted)", file=sys.stderr)
    if p.fitness == "recovery":
      shown = f"error {-p.best:.3f} m (lower is better) mean {-p.mean:.3f}"
    else:
      shown = f"best {p.best:.3f} m mean {p.mean:.3f}"
    self.bar.set_postfix_str(f"{shown} steps/s {p.steps_per_s:,.0f}"
                             + (f" diverged {p.diverged}" if p.diverged else "") + eta)
    self.bar.refresh()

  def close(self):
    self.bar.close()
