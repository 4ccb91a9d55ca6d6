"""Recovery: the paper's experiment. Each damaged body evolves a new controller whose
trajectory matches the intact baseline (the paper's 100-point fitness); Table 2 reports
the distance it then travels. The paper's whole-episode detector runs before and after.
"""

from __future__ import annotations

import pathlib
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from mjx_recover import paper
from mjx_recover.config import Config
from mjx_recover.evolution import fitness as fit
from mjx_recover.evolution import islands
from mjx_recover.evolution import repertoire as rp
from mjx_recover.evolution.evaluators import make_evaluator
from mjx_recover.evolution.evolve import EvolveResult
from mjx_recover.evolution.search import damaged_generations, search_batch, search_damaged, search_text, seed_slots
from mjx_recover.evolution.ga import run_keys
from mjx_recover.evolution.starts import by_start, final_scenarios, generation_starts, start_scenarios
from mjx_recover.experiments import videos
from mjx_recover.experiments.detect import on_the_plant
from mjx_recover.experiments.context import RunContext
from mjx_recover.experiments.intact import Intact
from mjx_recover.faults import detection
from mjx_recover.sim import damage as dmg
from mjx_recover.sim import rollout as ro
from mjx_recover.sim.robot import Robot
from mjx_recover.storage import plots, report


class RecoveryResult(NamedTuple):
  """Recovery of S damage scenarios x R runs; host arrays.

  Attributes:
    damages: the S scenarios.
    genomes: (S, R, G) best recovered controller of every run.
    error: (S, R) its re-simulated trajectory's error to the baseline (m; the paper's
      fitness); the search's own value is ``-evolve.history.best[-1]`` (MAP-Elites: the
      best distance, ``evolve.history.best[-1]``; the search has no GA states).
    recovered: trajectories of those controllers on their damaged bodies from the damage's
      own start, (S, R, ...).
    unadapted: the intact controller on each damaged body, (S, ...).
    evolve: the search's result (history best is -error).
    compile_s: all compilation of this experiment.
    start_distance_x: (S, R, starts) distance along +X of each recovered controller from
      every start pose the GA scored it from (:func:`mjx_recover.evolution.starts.start_poses`; the first is ``distance_x``).
    island: (S, R) which of the run's searches it kept (``cfg.islands``; 0 the run's own,
      and always 0 for a damage without islands).
    searches: (S,) how many searches each run of a damage kept the best of.
    island_record: what that choice was made from (:func:`mjx_recover.evolution.islands.keep_best`;
      empty without islands).
  """

  damages: list
  genomes: np.ndarray
  error: np.ndarray
  recovered: ro.Trajectory
  unadapted: ro.Trajectory
  evolve: EvolveResult
  compile_s: float
  start_distance_x: np.ndarray
  island: Optional[np.ndarray] = None
  searches: Optional[np.ndarray] = None
  island_record: Optional[dict] = None

  @property
  def distance_x(self) -> np.ndarray:
    """(S, R) distance along +X of each recovered controller on its damaged body."""
    return self.recovered.displacement[..., 0]

  @property
  def unadapted_distance_x(self) -> np.ndarray:
    """(S,) distance along +X of the intact controller on each damaged body."""
    return self.unadapted.displacement[..., 0]


def recover(robot: Robot, cfg: Config, intact: Intact, damages: list, progress=None,
            evaluator=None, unadapted: Optional[ro.Trajectory] = None, checkpoints=None,
            should_stop=None, seeds: Optional[np.ndarray] = None) -> RecoveryResult:
  """Evolves ``cfg.recovery_runs`` recoveries for each damage, all in one program, by
  ``cfg.recovery_method``: the paper's GA, or CMA-ES at its evaluations, with the fitness
  minus the paper's summed 100-point distance to the intact baseline; or MAP-Elites for
  distance along +X on the damaged body (not the paper's fitness), each run's controller
  its archive's best elite. With ``cfg.islands`` a run of those joints keeps the best of
  several such searches (:mod:`mjx_recover.evolution.islands`), all in the same program.

  Args:
    evaluator: a "recovery" evaluator to reuse (default: :func:`make_evaluator`'s,
      closed here).
    unadapted: the intact controller's trajectories on these damages, if already
      simulated (detection does); simulated here otherwise.
    checkpoints, should_stop: passed to :func:`evolve`.
    seeds: (S, K, G) genomes placed in the first K slots of every run's initial population
      (MAP-Elites: first batch) of each damage (``recovery_init="repertoire"``: its best
      elites for that body).
  """
  if cfg.recovery_init == "repertoire" and seeds is None:
    raise ValueError("--recovery-init repertoire needs a repertoire (--repertoire DIR)")
  islands.check(robot, cfg, damages)
  stack = islands.slots(robot, cfg, damages)
  searched = [damages[i] for i in stack.owner]  # every damage once, then the further islands
  ev = evaluator or make_evaluator(robot, cfg, "recovery", search_batch(cfg, len(stack.owner), cfg.recovery_runs))
  compile_before = ev.compile_s
  try:
    s = len(damages)
    baseline = np.broadcast_to(intact.baseline_xy, (len(searched),) + intact.baseline_xy.shape)
    seed = {"intact": intact.genome, "repertoire": None if seeds is None else seeds[stack.owner]}.get(cfg.recovery_init)
    keys = islands.keys(run_keys(cfg.seed, s, cfg.recovery_runs, stream=1), stack)
    genomes, res = search_damaged(ev, start_scenarios(robot, cfg, searched), keys, baseline=baseline,
                                  seed_genome=seed, progress=progress, checkpoints=checkpoints,
                                  should_stop=should_stop, restarts=generation_starts(robot, cfg, searched),
                                  finals=final_scenarios(robot, cfg, searched))
    genomes, res, kept_island, record = islands.keep_best(stack, genomes, res, cfg.recovery_method)
    sc = start_scenarios(robot, cfg, damages)
    # Without ``unadapted``, the intact controller on each damaged body joins the recovered
    # ones as one more run: one program (one compilation) instead of two shapes. Every
    # start pose is re-simulated; the damage's own (the first) is the reported one.
    extra = [] if unadapted is not None else [np.broadcast_to(intact.genome, (s, 1) + intact.genome.shape)]
    both = by_start(ev.simulate(sc, np.repeat(np.concatenate([genomes, *extra], 1), cfg.starts, 0)),
                    cfg.starts)
    runs = genomes.shape[1]
    recovered = jax.tree.map(lambda a: a[:, 0, :runs], both)
    start_distance_x = np.moveaxis(np.asarray(both.displacement[:, :, :runs, 0]), 1, 2)
    if unadapted is None:
      unadapted = jax.tree.map(lambda a: a[:, 0, -1], both)
  finally:
    if evaluator is None:
      ev.close()
  # The error of the re-simulated trajectories, so that the error and the distance of a
  # Table 2 row describe one simulation (MJX re-simulating at another batch shape can
  # differ from the GA's own evaluation by a few per cent: chaotic gait, XLA:CPU code
  # that depends on the batch shape; equal on the C backend).
  error = np.asarray(fit.trajectory_error(recovered, jnp.asarray(intact.baseline_xy)))
  return RecoveryResult(damages=list(damages), genomes=genomes, error=error, recovered=recovered,
                        unadapted=unadapted, evolve=res, compile_s=ev.compile_s - compile_before,
                        start_distance_x=start_distance_x, island=kept_island,
                        searches=np.bincount(stack.owner, minlength=s), island_record=record)


def recovery_batch(robot: Robot, cfg: Config, damages: list) -> int:
  """Rollouts a recovery of ``damages`` scores at a time: every search, islands too."""
  return search_batch(cfg, len(islands.slots(robot, cfg, damages).owner), cfg.recovery_runs)


def table2_rows(robot: Robot, rec: RecoveryResult, intact: Intact) -> list[dict]:
  """One row per scenario, computed from the re-simulated recovered controllers."""
  rows = []
  for i, damage in enumerate(rec.damages):
    joint = dmg.joint_of(robot, damage)
    paired = joint.paper_joint if joint and damage.faults[0].kind == "lost" else None
    theirs = paper.TABLE2.get(paired)
    d = rec.distance_x[i]
    split = {}
    if rec.searches is not None and rec.searches.max() > 1:  # cfg.islands: how many searches, which one each run kept
      split = {"searches_per_run": int(rec.searches[i]), "kept_islands": rec.island[i].tolist()}
    rows.append({
        **dmg.scenario_columns(robot, damage),
        "unadapted_distance_x": float(rec.unadapted_distance_x[i]),
        "mean_distance_x": float(np.mean(d)),
        "std_distance_x": float(np.std(d)),
        "recovery_ratio": float(np.mean(d) / intact.distance_x),
        "run_distances_x": d.tolist(),
        # The mean over every start pose the GA scored on (the same as mean_distance_x with one).
        "mean_distance_x_over_starts": float(np.mean(rec.start_distance_x[i])),
        "mean_trajectory_error": float(np.mean(rec.error[i])),
        # Is it still a gait: the paper's fitness sees only the torso's (x, y).
        "upright_fraction": float(np.mean(rec.recovered.upright_fraction[i])),
        "upside_down_runs": int(np.sum(rec.recovered.upside_down[i])),
        "paper_joint": paired if theirs else None,
        "paper_mean_distance": theirs[0] if theirs else None,
        "paper_std_distance": theirs[1] if theirs else None,
        "paper_recovery_ratio": theirs[2] if theirs else None,
        **split,
    })
  return rows


class DetectionResult(NamedTuple):
  calibration: "object"  # detection.Calibration
  scenarios: list[dict]  # one verdict per damage
  trajectories: ro.Trajectory  # intact controller on each damage, (S, ...)


def detect(robot: Robot, cfg: Config, intact: Intact, damages: list, det=None,
           evaluator=None, genomes: Optional[np.ndarray] = None
           ) -> DetectionResult:
  """Scores a controller on each damaged body against the calibrated threshold.

  One batched simulation covers the damaged bodies and the perturbed intact starts.

  Args:
    genomes: (S, G) controller per damage; default the intact controller everywhere
      (detection before recovery). Calibration always uses the intact controller.
  """
  det = det or cfg.detection
  ev = evaluator or make_evaluator(robot, cfg, "recovery")
  pert = detection.intact_perturbations(robot, det)
  sc = dmg.stack([dmg.scenario(robot, d) for d in damages] + pert)
  g = np.broadcast_to(intact.genome, (len(damages) + len(pert), 1, intact.genome.size)).copy()
  if genomes is not None:
    g[:len(damages), 0] = genomes
  try:
    traj = jax.tree.map(lambda a: a[:, 0], ev.simulate(sc, g))
  finally:
    if evaluator is None:
      ev.close()
  scores = np.asarray(fit.trajectory_error(traj, jnp.asarray(intact.baseline_xy)))
  scores = np.where(np.isfinite(scores), scores, np.inf)
  cal = detection.calibrate(scores[len(damages):], det)
  verdicts = [detection.verdict(scores[i], cal, d.name) for i, d in enumerate(damages)]
  return DetectionResult(calibration=cal, scenarios=verdicts,
                         trajectories=jax.tree.map(lambda a: a[:len(damages)], traj))


LABEL = "table 2"


def label(damages: list, experiment: str) -> str:
  """The progress label of a recovery of ``damages``."""
  return LABEL if experiment in ("pipeline", "table2") else f"recover {damages[0].name}"


def repertoire_seeds(ctx: RunContext, robot: Robot, cfg: Config, intact: Intact, folder: str, damages: list,
                     ev) -> tuple[np.ndarray, int]:
  """(S, K, G): for each damage, the repertoire's best elites on that body by the paper's
  fitness, as many as the GA keeps (P // 2) or MAP-Elites scores in its first batch; and
  how many elites were tried on each damaged body to rank them (rollouts outside the
  search's own evaluations)."""
  archive, _ = rp.load(pathlib.Path(folder) / "repertoire.npz")
  ranked = rp.recover(robot, intact, archive, damages, ev).ranked
  tried = int(ranked.shape[1])
  k = min(seed_slots(cfg), tried)
  ctx.say(f"recovery seeded with the repertoire's best {k} elites for each damage ({folder}; "
          f"{tried} elites tried on each damaged body)")
  return rp.seeds(archive, ranked, k), tried


def run(ctx: RunContext, robot: Robot, cfg: Config, intact: Intact, damages: list, name: str,
        video: bool = False, repertoire: Optional[str] = None) -> dict:
  """Detects (Table 2's runs: the residual detector on the plant, then the paper's
  detector), recovers and reports ``damages``; writes the table, arrays, figures (and
  videos); returns the summary's part."""
  plant, plant_s = on_the_plant(ctx, robot, cfg, intact, damages) if name == LABEL else (None, 0.0)
  ctx.check_stop("the paper's detector")
  with make_evaluator(robot, cfg, "recovery", recovery_batch(robot, cfg, damages)) as ev:
    seeds, tried = repertoire_seeds(ctx, robot, cfg, intact, repertoire, damages, ev) if repertoire else (None, 0)
    before = detect(robot, cfg, intact, damages, evaluator=ev)
    detection = {"scenarios": before.scenarios, "threshold": before.calibration.threshold,
                 "false_alarm_rate": before.calibration.false_alarm_rate,
                 "detection_rate": float(np.mean([v["detected"] for v in before.scenarios])),
                 "calibration_scores": before.calibration.calibration_scores.tolist(),
                 "holdout_scores": before.calibration.holdout_scores.tolist()}
    ctx.say(report.detection_text(detection))
    with ctx.progress(name, damaged_generations(cfg)) as bar:
      rec = recover(robot, cfg, intact, damages, progress=bar, evaluator=ev, unadapted=before.trajectories,
                    should_stop=ctx.stop, seeds=seeds,
                    checkpoints=ctx.checkpoints("recovery", cfg, robot, damages=[d.name for d in damages]))
    if rec.evolve.resumed_from:
      ctx.say(f"{name}: resumed from the checkpoint of generation {rec.evolve.resumed_from}")
    after = detect(robot, cfg, intact, damages, evaluator=ev, genomes=rec.genomes[:, 0])
    compile_s = ev.compile_s
  detection["after_recovery"] = after.scenarios
  if plant is not None:
    detection["plant"] = plant
  rows = table2_rows(robot, rec, intact)
  seeded = {"intact": ", seeded with the intact genome",
            "repertoire": f", seeded with the best elites of the repertoire in {repertoire} (all {tried} tried once "
                          "on each damaged body first)"}.get(cfg.recovery_init, "")
  ctx.table("table2.md", report.table2_markdown(rows, intact.distance_x, cfg.recovery_runs, cfg.upright,
                                                   search_text(cfg) + seeded, cfg.recovery_method == "map-elites"))
  ctx.write_text("table2.csv", report.table2_csv(rows))
  ctx.write_npz("recovery.npz", genomes=rec.genomes, error=rec.error, distance_x=rec.distance_x,
                xy=rec.recovered.xy, start_xy=rec.recovered.start_xy, touch=rec.recovered.touch,
                unadapted_xy=rec.unadapted.xy, unadapted_start_xy=rec.unadapted.start_xy,
                unadapted_touch=rec.unadapted.touch, damages=np.array([d.name for d in damages]),
                **({"best_distance_x": rec.evolve.history.best} if cfg.recovery_method == "map-elites"
                   else {"best_error": -rec.evolve.history.best}), **(rec.evolve.final or {}),
                **({"island": rec.island, **rec.island_record} if cfg.islands else {}))
  _figures(ctx, robot, cfg, intact, rec, rows)
  if video and ctx.primary:
    videos.write(ctx, robot, cfg, intact, rec)
  ev_res = rec.evolve
  return {
      "table2": rows,
      "detection": detection,
      "recovery": {"runs": cfg.recovery_runs, "method": cfg.recovery_method, "init": cfg.recovery_init,
                   "upright": cfg.upright, "seed_rollouts_per_damage": tried, "islands": [list(p) for p in cfg.islands],
                   "file": "recovery.npz", "resumed_from": ev_res.resumed_from,
                   "compile_s": compile_s, "run_s": ev_res.run_s, "env_steps": ev_res.env_steps,
                   "env_steps_per_s": ev_res.env_steps / ev_res.run_s, "plant_detection_s": plant_s},
      "diverged_rollouts_recovery": int(ev_res.history.diverged.sum()),
  }


def _figures(ctx: RunContext, robot: Robot, cfg: Config, intact: Intact, rec: RecoveryResult, rows: list) -> None:
  """Figs. 4b, 6 and 7 (one per damage) and the recovery curves."""
  names = [r["name"] if r["joint"] is None else f"{r['joint']}: {r['name']}" for r in rows]
  ctx.figure(plots.trajectories, "fig4b_unadapted.png", intact.baseline_xy,
             dict(zip(names, rec.unadapted.relative_xy)), "Intact controller on the damaged bodies (Fig. 4b)")
  ctx.figure(plots.trajectory_panels, "fig6_recovered.png", intact.baseline_xy,
             dict(zip(names, rec.recovered.relative_xy)),
             "Recovered controllers (solid) against the intact gait (dotted) (Fig. 6)")
  feet = [f.site.replace("foot_", "") for f in robot.spec.feet]
  dt = cfg.episode.control_dt(robot.timestep)
  for i, name in enumerate(names):
    best = int(np.argmin(rec.error[i]))
    ctx.figure(plots.gait_diagrams, f"fig7_gait_{videos.tag(rec.damages[i])}.png",
               {"intact body, intact controller": intact.touch,
                f"damaged ({name}), intact controller": rec.unadapted.touch[i],
                f"damaged ({name}), recovered controller": rec.recovered.touch[i, best]},
               feet, dt, seconds=min(cfg.episode_seconds, 4.0), episode_seconds=cfg.episode_seconds,
               up={f"damaged ({name}), intact controller": rec.unadapted.up[i],
                   f"damaged ({name}), recovered controller": rec.recovered.up[i, best]})
  if cfg.recovery_method == "map-elites":  # the search's own value is a distance
    sign, label, title = 1, "distance along +X (m), higher is better", "Recovery by MAP-Elites: best elite per iteration"
    caption = ("MAP-Elites for distance on each damaged body (not the paper's fitness). Line: the mean over the "
               "runs of each iteration's best elite; band: the best to the worst run.")
  else:  # minus the paper's error
    sign, label, title = -1, "trajectory error to the baseline (m), lower is better", "Recovery: best per generation"
    caption = ("The paper's fitness: the summed distance of 100 torso positions to the intact gait's. "
               "Line: the mean over the runs of each generation's best; band: the best to the worst run.")
  ctx.figure(plots.fitness_curves, "recovery_curves.png",
             {n: sign * rec.evolve.history.best[:, i] for i, n in enumerate(names)}, label, title, caption=caption)
