"""The closed loop: the plant breaks, detection fires, diagnosis picks a hypothesis,
recovery evolves a controller in the self-model built from it, and that controller runs
on the plant; the transfer ratio says how much of the self-model's promise the plant keeps.

Every recovery run is measured on the plant; the one the robot would deploy is chosen
without the plant, by how well its distance holds on self-models drawn off the model's
parameters (:func:`deploy_scores`).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from mjx_recover.config import Config
from mjx_recover.evolution.evaluators import make_evaluator
from mjx_recover.evolution.evolve import generation_batch
from mjx_recover.evolution.starts import fresh_poses, start_poses
from mjx_recover.experiments.context import RunContext
from mjx_recover.experiments.detect import diagnose
from mjx_recover.experiments.intact import Intact
from mjx_recover.experiments.recovery import recover
from mjx_recover.faults import mismatch as mm
from mjx_recover.faults import plant as pl
from mjx_recover.sim import damage as dmg
from mjx_recover.sim.robot import Robot
from mjx_recover.storage import report

FRESH_STARTS = 8  # randomised plant starts the recovered controllers are also measured from
DEPLOY_STREAM = 0xDE9  # the random stream of the self-models that choose the deployed run


def label(planned: list) -> str:
  """The progress label of a closed loop over ``planned`` faults."""
  return f"closed loop: recover {len(planned)} diagnosed"


def run(ctx: RunContext, robot: Robot, cfg: Config, intact: Intact, planned: list) -> dict:
  """The plant breaks, detection fires, diagnosis picks a hypothesis, recovery evolves a
  controller in the self-model built from it, and that controller runs on the plant."""
  ctx.check_stop("fault diagnosis")
  res = diagnose(robot, cfg, intact.genome, planned, levels=("noise",),
                 check_stop=lambda: ctx.check_stop("fault diagnosis", True))
  seen = [r for r in res.rows if r["sensors"] == "all"]  # the robot uses every sensor it has
  for r in seen:
    delay = "-" if r["detection_delay_s"] is None else f"{r['detection_delay_s']:.2f} s"
    ctx.say(f"  {r['fault']:>9}: detected {'yes' if r['detected'] else 'no'} (delay {delay}), "
          f"diagnosis {r['diagnosis'] or '-'}")
  found = [r for r in seen if r["detected"]]
  rec = None
  # Self-model and plant from the same start poses, the GA's (the model's own start, and
  # with --starts the perturbed ones: with --resample-starts those of generation 0), each
  # distance their mean; then on the plant from starts the GA never saw.
  starts, fresh = start_poses(robot, cfg), fresh_poses(robot, FRESH_STARTS, cfg.seed)
  if found:
    damages = [dmg.parse(r["diagnosis_damage"], robot) for r in found]
    ctx.say(f"  recovery in the self-model from {cfg.starts} start{'s' if cfg.starts > 1 else ''}"
          + (", resampled every generation" if cfg.resample_starts else "")
          + (f", lock angles jittered by up to {cfg.lock_noise_deg:g} deg" if cfg.lock_noise_deg else "")
          + (f", the perturbed starts on self-models {100 * cfg.model_spread:g} % off" if cfg.model_spread else "")
          + ("" if cfg.starts == 1 else " (--starts 1: the paper's one start)"))
    with ctx.progress(label(planned), cfg.generations) as bar, make_evaluator(
        robot, cfg, "recovery", generation_batch(cfg, len(damages), cfg.recovery_runs)) as ev:
      rec = recover(robot, cfg, intact, damages, progress=bar, evaluator=ev, should_stop=ctx.stop,
                    checkpoints=ctx.checkpoints("recovery", cfg, robot, damages=[d.name for d in damages]))
      model_fresh = model_distances(robot, ev, rec.genomes, damages, fresh)[:, 0]  # (S, R)
      deploy = deploy_scores(robot, cfg, ev, rec.genomes, damages, starts)  # (S, R)

  def on_plant(genomes, damage, poses):
    """(N, len(poses)) distances of each genome from each pose."""
    n, m = len(genomes), len(poses)
    return plant_distances(robot, cfg, np.repeat(genomes, m, 0), [damage] * (n * m), cfg.faults.noise, cfg.seed,
                           poses=np.tile(poses, (n, 1))).reshape(n, m)

  plant_intact = float(on_plant(intact.genome[None], "intact", starts).mean())
  plant_intact_fresh = float(on_plant(intact.genome[None], "intact", fresh).mean())
  rows = []
  for r in seen:
    runs = range(cfg.recovery_runs) if r["detected"] else [None]
    if r["detected"]:
      s = found.index(r)
      on_starts = on_plant(rec.genomes[s], r["true_damage"], starts).mean(1)
      on_fresh = on_plant(rec.genomes[s], r["true_damage"], fresh).mean(1)
    for k in runs:
      row = {"damage": r["fault"], "run": k, "detected": r["detected"],
             "detection_delay_s": r["detection_delay_s"], "diagnosis": r["diagnosis"],
             "diagnosed_correctly": r["diagnosed_correctly"], "starts": cfg.starts,
             "resample_starts": cfg.resample_starts, "lock_noise_deg": cfg.lock_noise_deg,
             "model_spread": cfg.model_spread, "deploy_spread": cfg.faults.deploy_spread,
             "deploy_score_x": None, "deployed": None, "model_distance_x": None,
             "plant_distance_x": None, "transfer_ratio": None, "recovery_ratio": None,
             "plant_distance_x_new_starts": None, "recovery_ratio_new_starts": None,
             "model_distance_x_new_starts": None, "transfer_ratio_new_starts": None}
      if k is not None:
        model = float(rec.start_distance_x[s, k].mean())
        row.update(deploy_score_x=float(deploy[s, k]), deployed=bool(k == int(np.argmax(deploy[s]))),
                   model_distance_x=model, plant_distance_x=float(on_starts[k]),
                   transfer_ratio=float(on_starts[k] / model) if model else None,
                   recovery_ratio=float(on_starts[k] / plant_intact),
                   plant_distance_x_new_starts=float(on_fresh[k]),
                   recovery_ratio_new_starts=float(on_fresh[k] / plant_intact_fresh),
                   model_distance_x_new_starts=float(model_fresh[s, k]),
                   transfer_ratio_new_starts=float(on_fresh[k] / model_fresh[s, k]) if model_fresh[s, k] else None)
      rows.append(row)
  ctx.table("closed_loop.md", report.closed_loop_markdown(rows, plant_intact, intact.distance_x, plant_intact_fresh))
  return {"closed_loop": rows, "closed_loop_transfer": report.transfer_at_target(rows),
          "closed_loop_deployed": report.deployed_transfer(rows),
          "closed_loop_plant_intact_distance_x": plant_intact,
          "closed_loop_plant_intact_distance_x_new_starts": plant_intact_fresh,
          "fault_diagnosis": {"settings": res.settings, "false_alarms": res.false_alarms, "rows": res.rows}}


def plant_distances(robot: Robot, cfg: Config, genomes: np.ndarray, damages: list, noise, seed: int = 0,
                    poses: Optional[np.ndarray] = None) -> np.ndarray:
  """(N,) distance along +X of each genome (N, G) on the plant, damaged from the start.

  ``damages`` are damage texts (``"lost:5"``, ``"locked:4:12.5"``, ``"intact"``), one per
  genome; ``poses`` (N, nq) their start poses (default the model's); a locked joint
  starts at its angle. C MuJoCo, the sensors' ``noise`` on the controller's touch input,
  the episode of ``cfg``, the plant's mismatch of ``cfg`` and ``seed``; distances from the
  true state.
  """
  rng = np.random.default_rng(seed)
  mismatch = mm.draw(robot, cfg.faults.mismatch, seed)
  out = []
  for i, (genome, text) in enumerate(zip(genomes, damages)):
    damage = dmg.parse(text, robot)
    fault = damage.faults[0] if damage.faults else None
    q0 = dmg.start_pose(robot, damage, None if poses is None else poses[i])
    log = pl.run(robot, genome, cfg.controller, cfg.episode, fault, 0.0, noise, rng, start_qpos=q0,
                 mismatch=mismatch)
    x = robot.root_qpos[0]
    out.append(log.true_qpos[-1, x] - log.true_qpos[0, x])
  return np.array(out)


def deploy_scores(robot: Robot, cfg: Config, evaluator, genomes: np.ndarray, damages: list,
                  poses: np.ndarray) -> np.ndarray:
  """(S, R) what the deployed run is chosen by: each genome's (S, R, G) worst distance along
  +X over ``cfg.faults.deploy_models`` self-models of its damage whose parameters are drawn at
  scale ``cfg.faults.deploy_spread`` (:func:`mjx_recover.faults.mismatch.draw`, the seed's
  DEPLOY_STREAM: neither the plant's numbers nor the GA's), on each the mean over ``poses``
  (M, nq); with a spread of 0 its mean distance in the self-model itself. One batch."""
  spread = cfg.faults.deploy_spread
  errors = ([mm.draw(robot, spread, cfg.seed, index=(DEPLOY_STREAM, k)) for k in range(cfg.faults.deploy_models)]
            if spread else [None])
  return model_distances(robot, evaluator, genomes, damages, poses, errors).min(1)


def model_distances(robot: Robot, evaluator, genomes: np.ndarray, damages: list, poses: np.ndarray,
                    errors: tuple = (None,)) -> np.ndarray:
  """(S, E, R) mean distance along +X of each genome (S, R, G) in the self-model of its damage
  (S of them) with each of ``errors`` (E parameter errors,
  :class:`mjx_recover.faults.mismatch.Mismatch`, or None: the self-model's own) from each of
  ``poses`` (M, nq) (a locked joint at its angle), in one batch."""
  fields = dmg.FIELDS + (dmg.ERROR_FIELDS if any(e is not None for e in errors) else ())
  sc = dmg.stack([dmg.scenario(robot, d, qpos=p, model_error=e, fields=fields)
                  for d in damages for e in errors for p in poses])
  traj = evaluator.simulate(sc, np.repeat(np.asarray(genomes), len(errors) * len(poses), 0))
  return np.asarray(traj.displacement[..., 0]).reshape(len(damages), len(errors), len(poses), -1).mean(2)
