"""The upper bound: each damaged body searched directly for distance along +X (the intact
gait's fitness) by the GA, CMA-ES or MAP-Elites, from random genomes or seeded by a
repertoire's elites that go farthest on that body: the most a recovery of that body could
travel, as far as that search finds."""

from __future__ import annotations

import pathlib
from typing import NamedTuple

import jax
import numpy as np

from mjx_recover.config import Config
from mjx_recover.evolution.evaluators import make_evaluator
from mjx_recover.evolution import repertoire as rp
from mjx_recover.evolution.search import damaged_generations, search_batch, search_damaged, search_text, seed_slots
from mjx_recover.evolution.ga import run_keys
from mjx_recover.evolution.starts import generation_starts, start_scenarios
from mjx_recover.experiments.context import RunContext
from mjx_recover.experiments.intact import Intact
from mjx_recover.sim import damage as dmg
from mjx_recover.sim.robot import Robot
from mjx_recover.storage import report


class UpperBoundResult(NamedTuple):
  """Each damaged body searched directly for distance along +X: what it can do at all.

  Attributes:
    damages: the S scenarios.
    genomes: (S, R, G) best controller of every run.
    distance_x: (S, R) its re-simulated distance along +X on its damaged body.
    best_fitness: (generations, S, R) the search's best distance after each generation
      (MAP-Elites: iteration).
    run_s: the search's wall time.
    env_steps: its simulated environment steps.
    resumed_from: the generation a checkpoint resumed it from (0: none).
    compile_s: all compilation of this experiment.
  """

  damages: list
  genomes: np.ndarray
  distance_x: np.ndarray
  best_fitness: np.ndarray
  run_s: float
  env_steps: int
  resumed_from: int
  compile_s: float


def upper_bound(robot: Robot, cfg: Config, damages: list, progress=None, evaluator=None,
                checkpoints=None, should_stop=None, seeds=None) -> UpperBoundResult:
  """Searches ``cfg.recovery_runs`` runs per damage for distance along +X (the intact
  gait's fitness) on the damaged body: the most a recovery of it could travel, which the
  paper's trajectory-matching fitness only approaches. By ``cfg.recovery_method``: the
  paper's GA or CMA-ES (all scenarios in one program), or MAP-Elites with
  ``cfg.repertoire``'s settings (the best elite of each archive). ``seeds`` (S, K, G), if
  given, lead each damage's start as in recovery (:func:`search_damaged`). Its own key
  stream (2), so it shares no random numbers with recovery (1)."""
  keys = run_keys(cfg.seed, len(damages), cfg.recovery_runs, stream=2)
  ev = evaluator or make_evaluator(robot, cfg, "distance_x", search_batch(cfg, len(damages), cfg.recovery_runs))
  compile_before = ev.compile_s
  try:
    sc = start_scenarios(robot, cfg, damages)
    own = jax.tree.map(lambda a: a[::cfg.starts], sc)  # each damage's own start
    genomes, res = search_damaged(ev, sc, keys, progress=progress, checkpoints=checkpoints, should_stop=should_stop,
                                  restarts=generation_starts(robot, cfg, damages), seed_genome=seeds)
    distance = ev.simulate(own, genomes).displacement[..., 0]
  finally:
    if evaluator is None:
      ev.close()
  return UpperBoundResult(damages, np.asarray(genomes), np.asarray(distance), np.asarray(res.history.best),
                          res.run_s, res.env_steps, res.resumed_from, ev.compile_s - compile_before)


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


def run(ctx: RunContext, robot: Robot, cfg: Config, intact: Intact, damages: list,
        repertoire: str | None = None) -> dict:
  """Evolves each damaged body for distance (seeded, with ``repertoire``, by the folder's
  elites that go farthest on each body); writes upper_bound.md and its arrays."""
  with make_evaluator(robot, cfg, "distance_x", search_batch(cfg, len(damages), cfg.recovery_runs)) as ev:
    seeds, tried, seeded = None, 0, ""
    if repertoire:
      archive, _ = rp.load(pathlib.Path(repertoire) / "repertoire.npz")
      ranked = rp.ranked_by_distance(robot, archive, damages, ev)
      tried = int(ranked.shape[1])
      seeds = rp.seeds(archive, ranked, min(seed_slots(cfg), tried))
      seeded = (f"; seeded with the {seeds.shape[1]} elites of the repertoire in {repertoire} that go farthest "
                f"on each body (all {tried} tried once on it first)")
      ctx.say(f"upper bound seeded with the repertoire's {seeds.shape[1]} farthest elites on each damaged body "
              f"({repertoire}; {tried} elites tried on each)")
    with ctx.progress(LABEL, damaged_generations(cfg)) as bar:
      ub = upper_bound(robot, cfg, damages, progress=bar, evaluator=ev, should_stop=ctx.stop, seeds=seeds,
                       checkpoints=ctx.checkpoints("upper_bound", cfg, robot, damages=[d.name for d in damages]))
  rows = upper_bound_rows(robot, ub, intact.distance_x)
  ctx.table("upper_bound.md", report.upper_bound_markdown(rows, intact.distance_x, cfg.recovery_runs,
                                                          search_text(cfg) + seeded))
  ctx.write_npz("upper_bound.npz", genomes=ub.genomes, distance_x=ub.distance_x,
                best_fitness=ub.best_fitness, damages=np.array([d.name for d in damages]))
  return {"upper_bound": rows,
          "upper_bound_timing": {"compile_s": ub.compile_s, "run_s": ub.run_s, "method": cfg.recovery_method,
                                 "init": cfg.recovery_init, "seed_rollouts_per_damage": tried,
                                 "env_steps": ub.env_steps, "resumed_from": ub.resumed_from}}
