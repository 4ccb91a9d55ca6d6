"""The upper bound: each damaged body searched directly for distance along +X (the intact
gait's fitness) by the GA, CMA-ES or MAP-Elites, from random genomes or seeded by a
repertoire's elites that go farthest on that body and by the controllers earlier runs
recovered for it: the most a recovery of that body could travel, as far as that search
finds."""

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
from mjx_recover.evolution.starts import final_scenarios, generation_starts, start_scenarios
from mjx_recover.experiments.context import RunContext
from mjx_recover.experiments.intact import Intact, same_robot
from mjx_recover.sim import damage as dmg
from mjx_recover.sim.robot import Robot
from mjx_recover.storage import report
from mjx_recover.storage import results as rs

# The files of a results folder that hold controllers per damage (``damages``, ``genomes``
# (S, R, G)): a recovery's and an upper bound's.
CONTROLLER_FILES = ("recovery.npz", "upper_bound.npz")


class UpperBoundResult(NamedTuple):
  """Each damaged body searched directly for distance along +X: what it can do at all.

  Attributes:
    damages: the S scenarios.
    genomes: (S, R, G) best controller of every run.
    distance_x: (S, R) its re-simulated distance along +X on its damaged body.
    seed_distance_x: (S, K) the search's seeds re-simulated in the same program (None
      unseeded): a seed that the search's best does not pass still bounds the body.
    best_fitness: (generations, S, R) the search's best distance after each generation
      (MAP-Elites: iteration).
    run_s: the search's wall time.
    env_steps: its simulated environment steps.
    resumed_from: the generation a checkpoint resumed it from (0: none).
    compile_s: all compilation of this experiment.
    final: MAP-Elites' final choice (``cfg.repertoire.final_elites`` or ``final_starts``
      above 1), what it was made from: ``final_genomes`` (S, R, K, G) and
      ``final_distance_x`` (S, R, K, N) as :func:`mjx_recover.evolution.search.reselect`
      gives them; None otherwise.
  """

  damages: list
  genomes: np.ndarray
  distance_x: np.ndarray
  seed_distance_x: np.ndarray | None
  best_fitness: np.ndarray
  run_s: float
  env_steps: int
  resumed_from: int
  compile_s: float
  final: dict | None = None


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
                                  restarts=generation_starts(robot, cfg, damages), seed_genome=seeds,
                                  finals=final_scenarios(robot, cfg, damages))
    found = np.asarray(genomes, np.float32)
    r = found.shape[1]
    both = found if seeds is None else np.concatenate([found, np.asarray(seeds, np.float32)], 1)
    distance = np.asarray(ev.simulate(own, both).displacement[..., 0])  # one program: runs, then seeds
  finally:
    if evaluator is None:
      ev.close()
  return UpperBoundResult(damages, found, distance[:, :r], None if seeds is None else distance[:, r:],
                          np.asarray(res.history.best), res.run_s, res.env_steps, res.resumed_from,
                          ev.compile_s - compile_before, res.final)


def upper_bound_rows(robot: Robot, ub: UpperBoundResult, intact_distance: float) -> list[dict]:
  """One row per scenario: the best distance its body reached when evolved for distance,
  and the bound: the farthest of the runs and of the seeds they started from."""
  rows = []
  for i, damage in enumerate(ub.damages):
    d = ub.distance_x[i]
    seed = None if ub.seed_distance_x is None else float(np.max(ub.seed_distance_x[i]))
    bound = max(float(np.max(d)), -np.inf if seed is None else seed)
    rows.append({**dmg.scenario_columns(robot, damage), "mean_distance_x": float(np.mean(d)), "std_distance_x": float(np.std(d)),
                 "max_distance_x": float(np.max(d)), "run_distances_x": d.tolist(), "seed_max_distance_x": seed,
                 "bound_distance_x": bound, "upper_bound_ratio": bound / intact_distance})
  return rows


def seed_controllers(folders: str, damages: list, cfg: Config, robot: Robot) -> np.ndarray:
  """(S, K, G) the controllers that the results folders ``folders`` (comma separated)
  recovered or bounded for each of ``damages`` (every run of each, folder after folder),
  for a bound that starts where they ended. One :class:`ResultsError` for a folder that is
  not readable, was evolved for another robot or lacks one of the damages, or for more
  controllers a body than the search's seed slots (:func:`seed_slots`)."""
  names, found = [d.name for d in damages], []
  for folder in folders.split(","):
    path = pathlib.Path(folder)
    what = f"--seed-runs {path}"
    files = [path / f for f in CONTROLLER_FILES if (path / f).is_file()]
    try:
      summary = rs.read_json(path / rs.SUMMARY)
      if not files:
        raise OSError(f"none of {', '.join(CONTROLLER_FILES)}")
      with np.load(files[0]) as saved:
        have, genomes = [str(n) for n in saved["damages"]], np.asarray(saved["genomes"], np.float32)
    except (OSError, KeyError, ValueError) as e:
      raise rs.ResultsError(f"{what}: no readable controllers there ({e})") from None
    same_robot(summary, cfg, robot, what, "seed from runs of this robot")
    missing = [n for n in names if n not in have]
    if missing:
      raise rs.ResultsError(f"{what} holds no controllers for {', '.join(missing)} (it has {', '.join(have)})")
    if genomes.shape[-1] != cfg.controller.genome_size:
      raise rs.ResultsError(f"{what}: genomes of {genomes.shape[-1]} weights, expected {cfg.controller.genome_size}")
    found.append(genomes[[have.index(n) for n in names]])
  seeds = np.concatenate(found, axis=1)
  if seeds.shape[1] > seed_slots(cfg):
    raise rs.ResultsError(f"--seed-runs gives {seeds.shape[1]} controllers a body, more than the search's "
                          f"{seed_slots(cfg)} seed slots")
  return seeds


LABEL = "upper bound"


def run(ctx: RunContext, robot: Robot, cfg: Config, intact: Intact, damages: list,
        repertoire: str | None = None, seed_runs: str | None = None) -> dict:
  """Evolves each damaged body for distance, seeded by the controllers of the folders in
  ``seed_runs`` for that body and then, with ``repertoire``, by that folder's elites that
  go farthest on it (as many as the search's seed slots hold); writes upper_bound.md and
  its arrays."""
  with make_evaluator(robot, cfg, "distance_x", search_batch(cfg, len(damages), cfg.recovery_runs)) as ev:
    seeds, tried, seeded = None, 0, ""
    if seed_runs:
      seeds = seed_controllers(seed_runs, damages, cfg, robot)
      seeded = f"; seeded with the {seeds.shape[1]} controllers the runs in {seed_runs} found for each body"
      ctx.say(f"upper bound seeded with {seeds.shape[1]} controllers a damaged body from {seed_runs}")
    free = seed_slots(cfg) - (0 if seeds is None else seeds.shape[1])  # slots left for the repertoire
    if repertoire and free:
      archive, _ = rp.load(pathlib.Path(repertoire) / "repertoire.npz")
      ranked = rp.ranked_by_distance(robot, archive, damages, ev)
      tried = int(ranked.shape[1])
      elites = rp.seeds(archive, ranked, min(free, tried))
      seeds = elites if seeds is None else np.concatenate([seeds, elites], axis=1)
      seeded += (f"{'; then' if seed_runs else '; seeded'} with the {elites.shape[1]} elites of the repertoire in "
                 f"{repertoire} that go farthest on each body (all {tried} tried once on it first)")
      ctx.say(f"upper bound seeded with the repertoire's {elites.shape[1]} farthest elites on each damaged body "
              f"({repertoire}; {tried} elites tried on each)")
    with ctx.progress(LABEL, damaged_generations(cfg)) as bar:
      ub = upper_bound(robot, cfg, damages, progress=bar, evaluator=ev, should_stop=ctx.stop, seeds=seeds,
                       checkpoints=ctx.checkpoints("upper_bound", cfg, robot, damages=[d.name for d in damages]))
  rows = upper_bound_rows(robot, ub, intact.distance_x)
  ctx.table("upper_bound.md", report.upper_bound_markdown(rows, intact.distance_x, cfg.recovery_runs,
                                                          search_text(cfg) + seeded))
  seeded_arrays = {} if ub.seed_distance_x is None else {"seed_distance_x": ub.seed_distance_x}
  ctx.write_npz("upper_bound.npz", genomes=ub.genomes, distance_x=ub.distance_x,
                best_fitness=ub.best_fitness, damages=np.array([d.name for d in damages]), **seeded_arrays,
                **(ub.final or {}))
  return {"upper_bound": rows,
          "upper_bound_timing": {"compile_s": ub.compile_s, "run_s": ub.run_s, "method": cfg.recovery_method,
                                 "init": cfg.recovery_init, "seed_rollouts_per_damage": tried,
                                 "seed_runs": seed_runs,
                                 "env_steps": ub.env_steps, "resumed_from": ub.resumed_from}}
