"""The experiments: the intact gait, recovery, Table 2 and fault detection.

Each is one batched program of scenarios x runs x population (see
:mod:`mjx_recover.evolve` and :mod:`mjx_recover.evaluators`). The names of the config,
the evaluators and the loop are importable from here too, as notebooks use them.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from mjx_recover import damage as dmg
from mjx_recover import fitness as fit
from mjx_recover import rollout as ro
from mjx_recover.config import BACKENDS, RECOVERY_INITS, Config, resolve_backend  # noqa: F401
from mjx_recover.evaluators import Evaluator, PoolEvaluator, make_evaluator, score  # noqa: F401
from mjx_recover.evolve import (EvolveResult, Interrupted, Progress, Stats, ask_all, best_of,  # noqa: F401
                                chunk_length, evolution_rollouts, evolve, initial_populations, run_keys,
                                tell_all)
from mjx_recover.robot import Robot


def perturbed_poses(robot: Robot, count: int, degrees: float, seed: list[int]) -> np.ndarray:
  """(count, nq) the model's pose with every hinge and the torso yaw offset by up to
  ``degrees`` (uniform), from the random stream ``seed``."""
  from mjx_recover import detection
  rng = np.random.default_rng(seed)
  jitter = detection.DetectionConfig(joint_noise_deg=degrees, yaw_noise_deg=degrees)
  return np.array([detection.perturbed_pose(robot, rng, jitter) for _ in range(count)]).reshape(count, robot.mj_model.nq)


def start_poses(robot: Robot, cfg: Config, generation: int = 0) -> np.ndarray:
  """(cfg.starts, nq) the poses every genome is scored from: the model's own, then
  ``starts - 1`` with every hinge and the torso yaw offset by up to ``start_noise_deg``
  (drawn from the seed; one set for every scenario and run, and for every generation
  unless ``resample_starts``, which draws generation g's from the seed and g)."""
  return np.concatenate([robot.mj_model.qpos0[None], perturbed_poses(robot, cfg.starts - 1, cfg.start_noise_deg,
                                                                     _stream(cfg, 0x57A7, generation))])


def _stream(cfg: Config, tag: int, generation: int) -> list[int]:
  """The random stream of what the starts draw (``tag``): the seed's, and with
  ``resample_starts`` each generation after the first its own (generation 0 keeps the seed's)."""
  return [cfg.seed, tag] + ([generation] if generation else [])


def start_damages(robot: Robot, cfg: Config, damages: list, generation: int = 0) -> list:
  """The (S x starts) damages the GA scores on, damage-major: each damage at every start;
  with ``lock_noise_deg``, start k >= 1 seizes each locked joint at its angle plus offset k
  (uniform within that many degrees, inside the joint's range; from the seed, and with
  ``resample_starts`` from the generation too), so that a recovery cannot owe its distance
  to the exact lock angle the diagnosis estimated."""
  offsets = np.random.default_rng(_stream(cfg, 0x10CC, generation)).uniform(
      -cfg.lock_noise_deg, cfg.lock_noise_deg, cfg.starts - 1)

  def seized(fault: dmg.Fault, offset: float) -> dmg.Fault:
    if fault.kind != "locked" or not offset:
      return fault
    return dmg.Fault("locked", fault.joint,
                     float(np.degrees(dmg.seizable(robot, fault.joint, np.radians(fault.value + offset)))))

  return [d if k == 0 else dmg.Damage(tuple(seized(f, offsets[k - 1]) for f in d.faults))
          for d in damages for k in range(cfg.starts)]


def start_scenarios(robot: Robot, cfg: Config, damages: list) -> dmg.Scenario:
  """The (S x starts) scenarios of :func:`start_damages`, each from its pose of
  :func:`start_poses` (the first is the damage's own start, as in the paper)."""
  poses = start_poses(robot, cfg)
  return dmg.stack([dmg.scenario(robot, d, qpos=poses[i % cfg.starts])
                    for i, d in enumerate(start_damages(robot, cfg, damages))])


def generation_starts(robot: Robot, cfg: Config, damages: list):
  """With ``resample_starts``, :func:`evolve`'s ``restarts``: generation g's starts
  (:class:`mjx_recover.evaluators.Restart`, S x starts each), laid out as
  :func:`start_scenarios` (each damage's own first, as it is); None without."""
  if not cfg.resample_starts:
    return None
  from mjx_recover.evaluators import Restart

  def at(generation: int) -> Restart:
    poses = start_poses(robot, cfg, generation)
    each = start_damages(robot, cfg, damages, generation)
    return Restart(qpos=np.stack([dmg.start_pose(robot, d, poses[i % cfg.starts]) for i, d in enumerate(each)]),
                   jnt_range=np.stack([dmg.joint_ranges(robot, d) for d in each]))

  return at


def by_start(tree, starts: int):
  """Arrays (S x starts, ...) of :func:`start_scenarios` as (S, starts, ...)."""
  return jax.tree.map(lambda a: a.reshape((-1, starts) + a.shape[1:]), tree)


class IntactResult(NamedTuple):
  genome: np.ndarray  # (G,) best controller
  distance_x: float
  initial_best_distance_x: float
  trajectory: ro.Trajectory  # of the best genome, touch recorded, host arrays
  baseline_xy: np.ndarray  # (samples, 2) relative to the start: the "intention"
  run_distances: np.ndarray  # (R,) best fitness of every run (with several starts, its mean over them)
  evolve: EvolveResult
  compile_s: float  # all compilation of this experiment, the final re-simulation's included


def evolve_intact(robot: Robot, cfg: Config, progress=None, checkpoints=None, should_stop=None,
                  evaluator=None) -> IntactResult:
  """Evolves the intact gait (fitness: distance along +X) over ``cfg.runs`` runs.

  ``checkpoints`` and ``should_stop`` are passed to :func:`evolve`; ``evaluator``
  defaults to :func:`make_evaluator`'s (closed here if made here).
  """
  ev = evaluator or make_evaluator(robot, cfg, "distance_x")
  try:
    sc = start_scenarios(robot, cfg, [dmg.INTACT])
    res = evolve(ev, sc, run_keys(cfg.seed, 1, cfg.runs, stream=0), progress=progress,
                 checkpoints=checkpoints, should_stop=should_stop,
                 restarts=generation_starts(robot, cfg, [dmg.INTACT]))
    genomes, fitness = best_of(res.states)
    r = int(np.argmax(fitness[0]))
    genome = genomes[0, r]
    # The baseline is the gait from the model's own start (the first), as in the paper.
    traj = jax.tree.map(lambda a: a[0], ev.simulate(jax.tree.map(lambda a: a[:1], sc), genome[None]))
  finally:
    if evaluator is None:
      ev.close()
  return IntactResult(
      genome=genome,
      # With several starts the GA's fitness is their mean; the gait's distance is its own start's.
      distance_x=float(fitness[0, r]) if cfg.starts == 1 else float(traj.displacement[0]),
      initial_best_distance_x=float(np.max(res.initial_fitness[0, r])),
      trajectory=traj,
      baseline_xy=traj.relative_xy,
      run_distances=fitness[0],
      evolve=res,
      compile_s=ev.compile_s,
  )


# The paper's Table 2: its joint -> (average distance, its std, performance recovery ratio).
# Its joints 1-4 are lower and 5-8 upper joints (PAPER_SEGMENTS): the table's header says
# the opposite, but the text ("upper joint failure (40%~57% recovered) ... lower joint
# disconnection (55%~70% recovered)"; "When the lower joint 1~4 are broken, joint 3 (61.6 %)
# ... joint 1 (69.2%)"), the numbers and Fig. 7 agree with each other, not with the header.
# A robot's description pairs its joints with these (JointSpec.paper_joint).
PAPER_SEGMENTS = {1: "lower", 2: "lower", 3: "lower", 4: "lower",
                  5: "upper", 6: "upper", 7: "upper", 8: "upper"}
PAPER_TABLE2 = {
    1: (29.388, 3.272, 0.692), 2: (30.722, 5.425, 0.723), 3: (26.182, 2.088, 0.616),
    4: (23.477, 4.133, 0.552), 5: (17.724, 2.086, 0.417), 6: (23.805, 4.388, 0.560),
    7: (24.475, 2.929, 0.576), 8: (17.375, 4.220, 0.409),
}
PAPER_INTACT_DISTANCE = 42.441


class Intact(NamedTuple):
  """What recovery needs of the intact gait: its controller and its baseline."""

  genome: np.ndarray  # (G,)
  baseline_xy: np.ndarray  # (samples, 2), relative to the start
  distance_x: float
  touch: Optional[np.ndarray] = None  # (control_steps, feet) of the intact gait, for gait diagrams


class RecoveryResult(NamedTuple):
  """Recovery of S damage scenarios x R runs; host arrays.

  Attributes:
    damages: the S scenarios.
    genomes: (S, R, G) best recovered controller of every run.
    error: (S, R) its re-simulated trajectory's error to the baseline (m; the paper's
      fitness); the GA's own value is ``-evolve.history.best[-1]``.
    recovered: trajectories of those controllers on their damaged bodies from the damage's
      own start, (S, R, ...).
    unadapted: the intact controller on each damaged body, (S, ...).
    evolve: the GA's result (history best is -error).
    compile_s: all compilation of this experiment.
    start_distance_x: (S, R, starts) distance along +X of each recovered controller from
      every start pose the GA scored it from (:func:`start_poses`; the first is ``distance_x``).
  """

  damages: list
  genomes: np.ndarray
  error: np.ndarray
  recovered: ro.Trajectory
  unadapted: ro.Trajectory
  evolve: EvolveResult
  compile_s: float
  start_distance_x: np.ndarray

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
  """Evolves ``cfg.recovery_runs`` recoveries for each damage, all in one program.

  Fitness: minus the paper's summed 100-point distance to the intact baseline.

  Args:
    evaluator: a "recovery" evaluator to reuse (default: :func:`make_evaluator`'s,
      closed here).
    unadapted: the intact controller's trajectories on these damages, if already
      simulated (detection does); simulated here otherwise.
    checkpoints, should_stop: passed to :func:`evolve`.
    seeds: (S, K, G) genomes placed in the first K slots of every run's initial population
      of each damage (``recovery_init="repertoire"``: its best elites for that body).
  """
  if cfg.recovery_init == "repertoire" and seeds is None:
    raise ValueError("--recovery-init repertoire needs a repertoire (--repertoire DIR)")
  ev = evaluator or make_evaluator(robot, cfg, "recovery")
  compile_before = ev.compile_s
  try:
    sc = start_scenarios(robot, cfg, damages)
    s = len(damages)
    baseline = np.broadcast_to(intact.baseline_xy, (s,) + intact.baseline_xy.shape)
    seed = {"intact": intact.genome, "repertoire": seeds}.get(cfg.recovery_init)
    res = evolve(ev, sc, run_keys(cfg.seed, s, cfg.recovery_runs, stream=1), baseline=baseline,
                 seed_genome=seed, progress=progress, checkpoints=checkpoints, should_stop=should_stop,
                 restarts=generation_starts(robot, cfg, damages))
    genomes, fitness = best_of(res.states)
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
                        start_distance_x=start_distance_x)


def amputations(robot: Robot) -> list:
  """The paper's eight scenarios: joint k broken, the body below it lost."""
  return [dmg.Damage((dmg.Fault("lost", j.number),)) for j in robot.spec.joints]


def _joint_of(robot: Robot, damage: dmg.Damage):
  """The joint of a single-fault damage (None for several faults)."""
  return robot.spec.joints[damage.faults[0].joint - 1] if len(damage.faults) == 1 else None


def scenario_columns(robot: Robot, damage: dmg.Damage) -> dict:
  """The columns that name a scenario in every table: joint, name, segment, damage."""
  joint = _joint_of(robot, damage)
  return {"joint": joint.number if joint else None, "name": joint.name if joint else damage.name,
          "segment": joint.segment if joint else None, "damage": damage.name}


def table2_rows(robot: Robot, rec: RecoveryResult, intact: Intact) -> list[dict]:
  """One row per scenario, computed from the re-simulated recovered controllers."""
  rows = []
  for i, damage in enumerate(rec.damages):
    joint = _joint_of(robot, damage)
    paired = joint.paper_joint if joint and damage.faults[0].kind == "lost" else None
    paper = PAPER_TABLE2.get(paired)
    d = rec.distance_x[i]
    rows.append({
        **scenario_columns(robot, damage),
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
        "paper_joint": paired if paper else None,
        "paper_mean_distance": paper[0] if paper else None,
        "paper_std_distance": paper[1] if paper else None,
        "paper_recovery_ratio": paper[2] if paper else None,
    })
  return rows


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
  the paper's trajectory-matching fitness only approaches. All scenarios in one program;
  its own key stream (2), so it shares no random numbers with recovery (1)."""
  ev = evaluator or make_evaluator(robot, cfg, "distance_x")
  compile_before = ev.compile_s
  try:
    sc = start_scenarios(robot, cfg, damages)
    res = evolve(ev, sc, run_keys(cfg.seed, len(damages), cfg.recovery_runs, stream=2),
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
    rows.append({**scenario_columns(robot, damage), "mean_distance_x": float(np.mean(d)), "std_distance_x": float(np.std(d)),
                 "max_distance_x": float(np.max(d)), "run_distances_x": d.tolist(),
                 "upper_bound_ratio": float(np.max(d) / intact_distance)})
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
  from mjx_recover import detection
  det = det or detection.DetectionConfig()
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


FAULT_KINDS = ("lost", "limp", "locked")  # the single-joint plant faults that detection is measured on


def single_faults(robot: Robot, kinds=FAULT_KINDS) -> list[dmg.Fault]:
  """Every joint with every kind of fault (a locked joint seizes at the angle it has then)."""
  return [dmg.Fault(kind, j.number, None) for kind in kinds
          for j in robot.spec.joints]


class DiagnosisResult(NamedTuple):
  """Detection and diagnosis on the plant; see :func:`diagnose`."""

  rows: list[dict]  # one per fault x noise x sensor set
  # "all", "torso" (noisy), "all, noise-free", "torso, noise-free" ->
  false_alarms: dict  # {"rate", "episodes", "alarms"} on that level's intact hold-out
  calibration: dict  # the same keys -> diagnosis.Calibration
  settings: dict


def diagnose(robot: Robot, cfg: Config, genome: np.ndarray, faults: list, dcfg=None, noise=None, *,
             fault_time: float = 1.0, detect_s: float = 1.0, calibration: int = 100, holdout: int = 100,
             seed: int = 0, levels=("noise", "noise-free")) -> DiagnosisResult:
  """Residual detection and hypothesis-bank diagnosis of ``faults`` on the plant.

  Each fault strikes a plant episode at ``fault_time``, once with the sensors' noise and
  once without (``levels``); intact episodes at the same noise level calibrate
  (``calibration``) and measure false alarms (``holdout``): a robot calibrates its detector
  with the sensors it has, so the noise-free faults are judged against noise-free intact
  runs (a noisy calibration would hide their residuals under the noise's share). Every
  start is randomised (hinges and torso yaw, as the paper's detector's perturbed starts). Each episode is tracked by the intact self-model with
  every sensor and with the torso and touch sensors only; each detected fault is then
  diagnosed by every hypothesis of :func:`diagnosis.hypotheses` over
  ``dcfg.window_s`` from the alarm. Impure: C MuJoCo plant runs, two MJX programs.
  """
  from mjx_recover import detection
  from mjx_recover import diagnosis as dg
  from mjx_recover import plant as pl
  dcfg = dcfg or dg.DiagnosisConfig()
  noise = pl.SensorNoise() if noise is None else noise
  if fault_time <= 0 or detect_s <= 0:
    raise ValueError(f"fault time and detection time must be positive, got {fault_time} and {detect_s}")
  if calibration < 1 or holdout < 1:
    raise ValueError("diagnosis needs at least one calibration and one hold-out episode")
  episode = ro.EpisodeConfig(seconds=fault_time + detect_s + dcfg.window_s,
                             control_substeps=cfg.control_substeps, samples=1)
  dt = episode.control_dt(robot.timestep)
  steps = episode.control_steps(robot.timestep)
  window = dg.window_steps(dcfg, dt)
  rng = np.random.default_rng(seed)
  starts = detection.DetectionConfig()

  def plant_run(fault, sensors):
    q0 = detection.perturbed_pose(robot, rng, starts)
    return pl.run(robot, genome, cfg.controller, episode, fault, fault_time, sensors, rng, start_qpos=q0)

  sensor_noise = {"noise": noise, "noise-free": pl.NOISE_FREE}
  episodes = calibration + holdout
  intact_logs = [plant_run(None, noise) for _ in range(episodes)]
  trials = [(f, level) for f in faults for level in levels]
  fault_logs = [plant_run(f, sensor_noise[level]) for f, level in trials]
  # Noise-free intact episodes last, so that the noisy ones and the faults' starts are
  # those of a run without them.
  calibrated = ["noise", "noise-free"] if "noise-free" in levels and "noise" in levels else ["noise"]
  free_logs = [plant_run(None, pl.NOISE_FREE) for _ in range(episodes)] if len(calibrated) == 2 else []
  logs = intact_logs + fault_logs + free_logs
  first = {"noise": 0, "noise-free": len(intact_logs) + len(fault_logs)}  # each level's intact episodes
  ch = pl.Channels.of(robot)
  tracker = dg.Tracker(robot, cfg.control_substeps, dcfg.resync_every, cfg.controller.touch_threshold)
  bank = dg.Bank.of(robot, dg.hypotheses(robot, dcfg.weak_factor))
  obs = np.stack([x.obs for x in logs])
  ctrl = np.stack([x.ctrl for x in logs])
  tracked = dg.track_intact(tracker, bank, obs, ctrl, dcfg.detector_gain)
  resid = {sensors: dg.residuals(obs, tracked[sensors][0], ch) for sensors in dg.SENSOR_SETS}
  cal, false_alarms, alarms = {}, {}, {}  # keyed (level, sensor set)
  for level in calibrated:
    for sensors, r in resid.items():
      i = first[level]
      cal[level, sensors] = c = dg.calibrate(r[i:i + calibration], robot, sensors, dcfg,
                                             sensor_noise[level].encoder_rad, dt)
      alarms[level, sensors] = dg.first_alarm(dg.detector(r, c), c.threshold)
      held = alarms[level, sensors][i + calibration:i + episodes] >= 0
      false_alarms[_calibration_name(level, sensors)] = {"rate": float(np.mean(held)), "episodes": holdout,
                                                         "alarms": int(held.sum())}
  judged = {level: level if level in calibrated else "noise" for level in levels}  # whose calibration

  # The bank, from each detected fault's alarm on.
  jobs = []  # (sequence, sensor set, window start, calibration), trials in order
  for t, (log, (_, level)) in enumerate(zip(fault_logs, trials)):
    for sensors in dg.SENSOR_SETS:
      a = alarms[judged[level], sensors][len(intact_logs) + t]
      if a >= log.fault_step - 1:
        jobs.append((len(intact_logs) + t, sensors, min(a + 1, steps - window), cal[judged[level], sensors]))
  scores, angles, spread = dg.score_bank(tracker, bank, obs, ctrl, jobs, tracked, window, dcfg.bank_gain,
                                         dcfg.lock_refinements)
  locked_deg = {(i - len(intact_logs), s): np.degrees(a) for (i, s, *_), a in zip(jobs, angles)}
  still = {(i - len(intact_logs), s): spread[b] < dcfg.still_factor if s == "all" else None
           for b, (i, s, *_) in enumerate(jobs)}
  stops = dg.at_stop(robot, angles)
  ranked = {key: dg.rank(scores[b], bank.names, still[key], stops[b]) for b, key in enumerate(still)}
  hyps = dict(zip(bank.names, dg.hypotheses(robot, dcfg.weak_factor)))

  def as_damage(name, t, sensors) -> str:
    """The hypothesis as a damage text recovery can build (a locked joint at its angle)."""
    d = hyps[name]
    if d.faults and d.faults[0].kind == "locked":
      joint = d.faults[0].joint
      return f"locked:{joint}:{locked_deg[(t, sensors)][joint - 1]:.3f}"
    return d.name

  def still_joints(mask) -> list[int]:
    return [] if mask is None else [int(j) + 1 for j in np.flatnonzero(mask)]

  rows = []
  for t, (fault, level) in enumerate(trials):
    truth = dg.hypothesis_name(dmg.Damage((fault,)))
    log = fault_logs[t]
    for sensors in dg.SENSOR_SETS:
      a = alarms[judged[level], sensors][len(intact_logs) + t]
      top = ranked.get((t, sensors), [])
      names = [name for name, _ in top]
      rows.append({
          "fault": truth, "noise": level, "sensors": sensors,
          "detected": bool(a >= log.fault_step - 1),
          "alarm_before_fault": bool(0 <= a < log.fault_step - 1),
          "detection_delay_s": float((a + 1 - log.fault_step) * dt) if a >= log.fault_step - 1 else None,
          "diagnosis": names[0] if names else None,
          "diagnosis_damage": as_damage(names[0], t, sensors) if names else None,
          "true_damage": truth if fault.kind != "locked" else (
              f"locked:{fault.joint}:{np.degrees(log.true_qpos[log.fault_step][robot.joint_qpos[fault.joint - 1]]):.3f}"),
          "top3": names[:3],
          "diagnosed_correctly": bool(names and names[0] == truth),
          "in_top3": truth in names[:3],
          "scores": {name: value for name, value in top[:5]},
          "still_encoders": still_joints(still.get((t, sensors))),
      })
  settings = {"fault_time_s": fault_time, "episode_s": episode.seconds, "window_s": dcfg.window_s,
              "resync_every": dcfg.resync_every, "drift": dcfg.drift, "margin": dcfg.margin,
              "persist_s": dcfg.persist_s, "persist_quantile": dcfg.persist_quantile,
              "detector_gain": dcfg.detector_gain, "bank_gain": dcfg.bank_gain,
              "lock_slack_rad": dcfg.lock_slack_rad,
              "lock_refinements": dcfg.lock_refinements, "still_factor": dcfg.still_factor,
              "calibration_episodes": calibration, "holdout_episodes": holdout,
              "hypotheses": bank.names, "noise": dataclasses.asdict(noise), "seed": seed}
  return DiagnosisResult(rows=rows, false_alarms=false_alarms, settings=settings,
                         calibration={_calibration_name(*key): c for key, c in cal.items()})


def _calibration_name(level: str, sensors: str) -> str:
  """"all", "torso" (noisy), "all, noise-free", "torso, noise-free"."""
  return sensors if level == "noise" else f"{sensors}, {level}"


def plant_distances(robot: Robot, cfg: Config, genomes: np.ndarray, damages: list, noise, seed: int = 0,
                    poses: Optional[np.ndarray] = None) -> np.ndarray:
  """(N,) distance along +X of each genome (N, G) on the plant, damaged from the start.

  ``damages`` are damage texts (``"lost:5"``, ``"locked:4:12.5"``, ``"intact"``), one per
  genome; ``poses`` (N, nq) their start poses (default the model's); a locked joint
  starts at its angle. C MuJoCo, the sensors' ``noise`` on the controller's touch input,
  the episode of ``cfg``; distances from the true state.
  """
  from mjx_recover import plant as pl
  rng = np.random.default_rng(seed)
  out = []
  for i, (genome, text) in enumerate(zip(genomes, damages)):
    damage = dmg.parse(text, robot)
    fault = damage.faults[0] if damage.faults else None
    q0 = dmg.start_pose(robot, damage, None if poses is None else poses[i])
    log = pl.run(robot, genome, cfg.controller, cfg.episode, fault, 0.0, noise, rng, start_qpos=q0)
    x = robot.root_qpos[0]
    out.append(log.true_qpos[-1, x] - log.true_qpos[0, x])
  return np.array(out)


def model_distances(robot: Robot, evaluator, genomes: np.ndarray, damages: list, poses: np.ndarray) -> np.ndarray:
  """(S, R) mean distance along +X of each genome (S, R, G) in the self-model of its damage
  (S of them) from each of ``poses`` (M, nq) (a locked joint at its angle), in one batch."""
  sc = dmg.stack([dmg.scenario(robot, d, qpos=p) for d in damages for p in poses])
  traj = evaluator.simulate(sc, np.repeat(np.asarray(genomes), len(poses), 0))
  return np.asarray(traj.displacement[..., 0]).reshape(len(damages), len(poses), -1).mean(1)


def fresh_poses(robot: Robot, count: int, seed: int) -> np.ndarray:
  """(count, nq) randomised starts the GA never saw (every hinge and the torso yaw
  within 1 degree, as the plant's episodes of :func:`diagnose` start)."""
  return perturbed_poses(robot, count, 1.0, [seed, 0xF5E5])
