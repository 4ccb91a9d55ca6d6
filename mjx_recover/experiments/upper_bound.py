"""The upper bound: each damaged body evolved directly for distance along +X (the intact
gait's fitness), the most a recovery of that body reached with this search."""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from mjx_recover.config import Config
from mjx_recover.evolution.evaluators import make_evaluator
from mjx_recover.evolution.evolve import EvolveResult, generation_batch
from mjx_recover.evolution.search import damaged_generations, evolve_damaged, search_text
from mjx_recover.evolution.ga import best_of, run_keys
from mjx_recover.evolution.starts import generation_starts, start_scenarios
from mjx_recover.experiments.context import RunContext
from mjx_recover.experiments.intact import Intact
from mjx_recover.sim import damage as dmg
from mjx_recover.sim.robot import Robot
from mjx_recover.storage import report


class UpperBoundResult(NamedTuple):
  """Each damaged body evolved directly for distance along +X: what it can do at all.

  Attributes:
    damages: the S scenarios.
    genomes: (S, R, G) best controller of every run.
    distance_x: (S, R) its re-simulated distance along +X on its damaged body.
    evolve: the GA's result.
    compile_s: all compilation of this experiment.
  """

  damages: list
  genomes: np.ndarray
  distance_x: np.ndarray
  evolve: EvolveResult
  compile_s: float


def upper_bound(robot: Robot, cfg: Config, damages: list, progress=None, evaluator=None,
                checkpoints=None, should_stop=None) -> UpperBoundResult:
  """Evolves ``cfg.recovery_runs`` runs per damage for distance along +X (the intact
  gait's fitness) on the damaged body: the upper bound of any recovery's distance, which
  the paper's trajectory-matching fitness only approaches; by ``cfg.recovery_method``. All scenarios in one program;
  its own key stream (2), so it shares no random numbers with recovery (1)."""
  ev = evaluator or make_evaluator(robot, cfg, "distance_x", generation_batch(cfg, len(damages), cfg.recovery_runs))
  compile_before = ev.compile_s
  try:
    sc = start_scenarios(robot, cfg, damages)
    res = evolve_damaged(ev, sc, run_keys(cfg.seed, len(damages), cfg.recovery_runs, stream=2),
                         progress=progress, checkpoints=checkpoints, should_stop=should_stop,
                         restarts=generation_starts(robot, cfg, damages))
    genomes, _ = best_of(res.states)
    own = jax.tree.map(lambda a: a[::cfg.starts], sc)  # each damage's own start
    distance = ev.simulate(own, genomes).displacement[..., 0]
  finally:
    if evaluator is None:
      ev.close()
  return UpperBoundResult(damages=damages, genomes=np.asarray(genomes), distance_x=np.asarray(distance),
                          evolve=res, compile_s=ev.compile_s - compile_before)


def upper_bound_rows(robot: Robot, ub: UpperBoundResult, intact_distance: float) -> list[dict]:
  """One row per scenario: the best distance its body reached when evolved for distance."""
  rows = []
  for i, damage in enumerate(ub.damages):
    d = ub.distance_x[i]
    rows.append({**dmg.scenario_columns(robot, damage), "mean_distance_x": float(np.mean(d)), "std_distance_x": float(np.std(d)),
                 "max_distance_x": float(np.max(d)), "run_distances_x": d.tolist(),
                 "upper_bound_ratio": float(np.max(d) / intact_distance)})
  return rows


LABEL = "upper bound"


def run(ctx: RunContext, robot: Robot, cfg: Config, intact: Intact, damages: list) -> dict:
  """Evolves each damaged body for distance; writes upper_bound.md and its arrays."""
  with ctx.progress(LABEL, damaged_generations(cfg)) as bar:
    ub = upper_bound(robot, cfg, damages, progress=bar, should_stop=ctx.stop,
                     checkpoints=ctx.checkpoints("upper_bound", cfg, robot, damages=[d.name for d in damages]))
  rows = upper_bound_rows(robot, ub, intact.distance_x)
  ctx.table("upper_bound.md", report.upper_bound_markdown(rows, intact.distance_x, cfg.recovery_runs,
                                                          search_text(cfg)))
  ctx.write_npz("upper_bound.npz", genomes=ub.genomes, distance_x=ub.distance_x,
                best_fitness=ub.evolve.history.best, damages=np.array([d.name for d in damages]))
  return {"upper_bound": rows,
          "upper_bound_timing": {"compile_s": ub.compile_s, "run_s": ub.evolve.run_s,
                                 "env_steps": ub.evolve.env_steps, "resumed_from": ub.evolve.resumed_from}}
