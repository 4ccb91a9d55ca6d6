"""What the user watches: the run's work per phase, its time left, the progress bar."""

from __future__ import annotations

import sys
import time

from mjx_recover.cli.runtime import primary
from mjx_recover.config import Config
from mjx_recover.evolution.evolve import evolution_rollouts, generation_batch
from mjx_recover.sim.backends import steps_per_second
from mjx_recover.experiments.context import Step


class Work:
  """The run's work per phase (rollouts, env-steps, the engine that runs it), printed at
  start-up as the run's plan, and the estimate of when the whole run ends.

  A phase on C MuJoCo or on MJX over XLA:CPU costs its env-steps. On an accelerator
  (``accelerator``) a batched program costs about the same at any batch (the step's
  latency bounds it: MJX-Warp on an H200 runs a step at batch 50 in 0.66 ms and at 2,000
  in 1.1 ms), so there the estimate counts a phase's batched episodes, ``rounds``, instead:
  one a generation, plus the initial population and the re-simulations. Phases still to
  come on the engine now running are estimated from the chunk just done; phases on
  another engine from :func:`mjx_recover.sim.backends.steps_per_second`.
  """

  def __init__(self, phases: dict[str, tuple[int, int]], rounds: dict[str, int] | None = None,
               engines: dict[str, str] | None = None, batches: dict[str, int] | None = None,
               accelerator: bool = False, processes: int = 1):
    self.phases = phases  # label -> (rollouts, env-steps), in the order they run
    self.rounds = rounds or {k: 1 for k in phases}  # label -> batched episodes, one after another
    self.engines = engines or {k: "mujoco" for k in phases}  # label -> "mujoco", "mjx" or "mjx-warp"
    self.batches = batches or {k: 1 for k in phases}  # label -> rollouts a generation
    self.accelerator, self.processes = accelerator, processes

  @classmethod
  def of(cls, cfg: Config, physics_steps: int, evolve_intact: bool, recovery: str | None,
         scenarios: int, calibration: int | None, engine=lambda batch: "mujoco",
         accelerator: bool = False, processes: int = 1) -> Work:
    """Intact gait (if evolved), the paper's detection before and after recovery (unless
    ``calibration`` is None), and recovery; ``engine(batch)`` names each phase's engine
    (:func:`mjx_recover.sim.backends.phase_backend`)."""
    phases, rounds, batches = {}, {}, {}
    if evolve_intact:
      phases["intact gait"] = evolution_rollouts(cfg, 1, cfg.runs) + 1  # + the best's re-simulation
      rounds["intact gait"] = cfg.generations + 2
      batches["intact gait"] = generation_batch(cfg, 1, cfg.runs)
    recovery_batch = generation_batch(cfg, scenarios, cfg.recovery_runs)
    if recovery is not None and calibration is not None:
      phases["detection"], rounds["detection"] = 2 * (scenarios + calibration), 2
      batches["detection"] = recovery_batch  # it runs on the recovery's evaluator
    if recovery is not None and cfg.recovery_method == "map-elites":  # one archive per damage and run
      archives, rep = scenarios * cfg.recovery_runs, cfg.repertoire
      # + the best elites' re-simulation from every start
      phases[recovery] = archives * cfg.starts * (rep.batch * (rep.iterations + 1) + 1)
      rounds[recovery], batches[recovery] = rep.iterations + 2, archives * cfg.starts * rep.batch
    elif recovery is not None:
      phases[recovery] = evolution_rollouts(cfg, scenarios, cfg.recovery_runs) + scenarios * cfg.starts * (
          cfg.recovery_runs + 1)  # + the recovered and unadapted re-simulations from every start
      rounds[recovery] = cfg.generations + 3
      batches[recovery] = recovery_batch
    return cls({k: (n, n * physics_steps) for k, n in phases.items()}, rounds,
               {k: engine(b) for k, b in batches.items()}, batches, accelerator, processes)

  def latency_bound(self, label: str) -> bool:
    """Whether phase ``label`` runs on the accelerator (its time follows its rounds)."""
    return self.accelerator and self.engines.get(label, "mujoco") != "mujoco"

  def modelled_seconds(self, label: str) -> float:
    """Phase ``label``'s seconds by the plan's rules (compilation not counted)."""
    engine, batch = self.engines[label], self.batches[label]
    if self.latency_bound(label):  # rounds of the generation batch, each a whole episode
      steps = self.phases[label][1] / max(1, self.phases[label][0])  # physics steps an episode
      return self.rounds[label] * steps * batch / steps_per_second(engine, batch, self.processes)
    return self.phases[label][1] / steps_per_second(engine, batch, self.processes)

  def plan(self) -> list[dict]:
    """One row per phase: label, engine, rollouts a generation, env-steps, modelled seconds."""
    return [{"phase": k, "engine": self.engines[k], "batch": self.batches[k], "env_steps": steps,
             "modelled_s": round(self.modelled_seconds(k), 1)} for k, (_, steps) in self.phases.items()]

  def text(self) -> str:
    def steps(n):
      return f"{n / 1e6:,.1f} M" if n >= 1e6 else f"{n / 1e3:,.0f} k"

    parts = [f"{k} {n:,} rollouts ({steps(k_steps)} env-steps) on {self.engines[k]}"
             for k, (n, k_steps) in self.phases.items()]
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
    ``steps_per_s`` (env-steps): the phases after it on the same engine at that rate
    (latency-bound: that phase's seconds per round), the others by the plan's rules."""
    if label not in self.phases:
      return self.left(label, fraction) / steps_per_s
    labels = list(self.phases)
    here = self.phases[label][1] / self.rounds[label] / steps_per_s  # seconds per round
    bound = self.latency_bound(label)
    rest = 1 - fraction
    seconds = here * self.rounds[label] * rest if bound else self.phases[label][1] * rest / steps_per_s
    for k in labels[labels.index(label) + 1:]:
      if self.engines[k] != self.engines[label]:
        seconds += self.modelled_seconds(k)
      else:
        seconds += here * self.rounds[k] if bound else self.phases[k][1] / steps_per_s
    return seconds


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
        rate = ("this chunk's seconds a generation, for every batched episode left" if self.work.latency_bound(self.label)
                else f"this chunk's {p.steps_per_s:,.0f} env-steps/s")
        self.tqdm.write(f"{self.label}: the whole run should end at about {end} (in {duration(seconds)}, "
                        f"at {rate}; compilation not counted)", file=sys.stderr)
    if p.fitness == "recovery":
      shown = f"error {-p.best:.3f} m (lower is better) mean {-p.mean:.3f}"
    elif p.fitness == "archive":
      shown = f"best {p.best:.3f} m cells filled {100 * p.mean:.0f} %"
    else:
      shown = f"best {p.best:.3f} m mean {p.mean:.3f}"
    self.bar.set_postfix_str(f"{shown} steps/s {p.steps_per_s:,.0f}"
                             + (f" diverged {p.diverged}" if p.diverged else "") + eta)
    self.bar.refresh()

  def close(self):
    self.bar.close()
