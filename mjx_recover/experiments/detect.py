"""Fault detection and diagnosis on the plant: a genuinely damaged C MuJoCo body, seen
through noisy sensors, tracked by the intact self-model; a residual detector raises the
alarm and a bank of damage hypotheses names the fault (:mod:`mjx_recover.faults`)."""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import time
from typing import Callable, NamedTuple, Optional

import numpy as np

from mjx_recover.config import Config
from mjx_recover.experiments.context import RunContext, Step
from mjx_recover.experiments.intact import Intact
from mjx_recover.faults import diagnosis as dg
from mjx_recover.faults import mismatch as mm
from mjx_recover.faults import observer
from mjx_recover.faults import plant as pl
from mjx_recover.faults import residuals
from mjx_recover.sim import damage as dmg
from mjx_recover.sim import rollout as ro
from mjx_recover.sim.backends import self_model_backend
from mjx_recover.sim.poses import perturbed_pose
from mjx_recover.sim.robot import Robot
from mjx_recover.storage import report


def faults(robot: Robot, scenarios: Optional[str], flag: str = "--scenarios") -> list[dmg.Fault]:
  """Single faults from ``KIND:JOINT,...`` (KIND lost, limp or locked; a bare joint is
  lost); None: every joint with every kind (a locked joint seizes at the angle it has then)."""
  if scenarios is None:
    return dmg.single_faults(robot)
  out = []
  for item in scenarios.split(","):
    kind, _, joint = item.strip().rpartition(":")
    kind = kind or "lost"
    if kind not in dmg.FAULT_KINDS or not joint:
      raise ValueError(f"{flag} {item.strip()!r}: each scenario is KIND:JOINT with KIND one of "
                       f"{', '.join(dmg.FAULT_KINDS)} (e.g. lost:5)")
    number = dmg.parse(f"lost:{joint}", robot).faults[0].joint
    out.append(dmg.Fault(kind, number, None))
  return out


def run(ctx: RunContext, robot: Robot, cfg: Config, intact: Intact, planned: list) -> dict:
  """Residual detection and diagnosis of every planned fault; writes diagnosis.md."""
  ctx.check_stop("fault diagnosis")
  t = time.perf_counter()
  episodes = cfg.faults.intact_episodes
  ctx.say(f"fault diagnosis: {len(planned)} faults x (noise, noise-free) on the plant, "
          f"{episodes} + {episodes} intact episodes at each noise level")
  with ctx.progress("fault diagnosis", 1) as bar:
    res = diagnose(robot, cfg, intact.genome, planned, check_stop=lambda: ctx.check_stop("fault diagnosis", True),
                   progress=bar)
  summary = report.diagnosis_summary(res.rows)
  ctx.table("diagnosis.md", report.diagnosis_markdown(res.rows, summary, res.false_alarms, res.settings))
  return {"fault_diagnosis": {"settings": res.settings, "false_alarms": res.false_alarms,
                              "thresholds": {k: (c.threshold * c.reach[c.use]).tolist()
                                             for k, c in res.calibration.items()},
                              "persistence_thresholds": {k: (c.threshold * c.persist_reach[c.persist_use]).tolist()
                                                         for k, c in res.calibration.items()},
                              "silence_thresholds_s": {k: (c.silence_margin * c.silence_reach).tolist()
                                                       for k, c in res.calibration.items()
                                                       if c.silence_reach is not None},
                              "summary": summary, "rows": res.rows, "wall_s": time.perf_counter() - t}}


def on_the_plant(ctx: RunContext, robot: Robot, cfg: Config, intact: Intact, damages: list
                 ) -> tuple[Optional[dict], float]:
  """The main job's detection: the residual detector and the hypothesis bank on the plant
  for every single-fault damage of ``damages``, with every sensor and its noise (the
  torso-only set, six times the bank's work, is the detect experiment's; the paper's
  whole-episode detector runs beside it, in :mod:`mjx_recover.experiments.recovery`).
  Writes diagnosis.md and keeps the part in the checkpoints, which a resumed run reads
  instead of detecting again; returns the summary's part and its wall seconds (None, 0.0
  when no damage is a single fault)."""
  single = [d.faults[0] for d in damages if len(d.faults) == 1]
  if not single:
    return None, 0.0
  phase = "fault detection on the plant"
  ctx.check_stop(phase)
  key = {"config": cfg.to_dict(), "robot": robot.fingerprint(), "damages": [d.name for d in damages],
         "intact_genome": hashlib.sha256(np.asarray(intact.genome, np.float32).tobytes()).hexdigest()}
  kept = ctx.kept("plant_detection", key)
  if kept is not None:  # a resumed run: it finished before the stop
    ctx.say(report.plant_detection_text(kept["part"]) + "\n  (as measured before the run was stopped)")
    return kept["part"], kept["seconds"]
  t = time.perf_counter()
  with ctx.progress(phase, 1) as bar:
    res = diagnose(robot, cfg, intact.genome, single, levels=("noise",), sensor_sets=("all",),
                   check_stop=lambda: ctx.check_stop(phase, True), progress=bar)
  summary = report.diagnosis_summary(res.rows)
  ctx.write_text("diagnosis.md", report.diagnosis_markdown(res.rows, summary, res.false_alarms, res.settings))
  part = {"settings": res.settings, "false_alarms": res.false_alarms, "summary": summary, "rows": res.rows}
  ctx.say(report.plant_detection_text(part))
  seconds = time.perf_counter() - t
  ctx.keep("plant_detection", key, {"part": part, "seconds": seconds})
  return part, seconds


class DiagnosisResult(NamedTuple):
  """Detection and diagnosis on the plant; see :func:`diagnose`."""

  rows: list[dict]  # one per fault x noise x sensor set
  # "all", "torso" (noisy), "all, noise-free", "torso, noise-free" ->
  false_alarms: dict  # {"rate", "episodes", "alarms"} on that level's intact hold-out
  calibration: dict  # the same keys -> diagnosis.Calibration
  settings: dict


def diagnose(robot: Robot, cfg: Config, genome: np.ndarray, faults: list, *,
             levels=("noise", "noise-free"), sensor_sets: tuple = observer.SENSOR_SETS,
             check_stop: Callable[[], None] = lambda: None,
             progress: Optional[Callable[[Step], None]] = None) -> DiagnosisResult:
  """Residual detection and hypothesis-bank diagnosis of ``faults`` on the plant.

  Each fault strikes a plant episode at ``cfg.faults.fault_time``, once with the sensors'
  noise (``cfg.faults.noise``) and once without (``levels``); ``cfg.faults.intact_episodes``
  intact episodes at the same noise level calibrate and as many measure false alarms
  (from ``cfg.seed``), all on one plant (with ``cfg.faults.mismatch``, one robot's
  parameter errors: :mod:`mjx_recover.faults.mismatch`): a robot calibrates its detector
  with the sensors it has, so the noise-free faults are judged against noise-free intact
  runs (a noisy calibration would hide their residuals under the noise's share). Every
  start is randomised (hinges and torso yaw, as the paper's detector's perturbed starts,
  ``cfg.detection``). Each episode is tracked by the intact self-model with each of
  ``sensor_sets`` (every sensor, "all"; the torso and touch sensors only, "torso"); the
  detector watches ``cfg.faults.diagnosis.watch_s`` after the fault's time (calibration,
  false alarms and alarms over the same span; the intact episodes end there), and each
  fault it detects there is diagnosed by every hypothesis of
  :func:`mjx_recover.faults.diagnosis.hypotheses` over the sensor set's window from the
  alarm (``window_s``; ``torso_window_s`` for the torso only). The self-model runs on
  :func:`mjx_recover.sim.backends.self_model_backend`'s engine (C MuJoCo by default).
  ``check_stop()`` is called before each plant episode (it raises to stop); ``progress`` gets a :class:`Step`
  after each plant episode, each tracking and the bank. Impure: C MuJoCo plant runs; on
  MJX, three compiled programs (the intact episodes' tracking, the faults' and the bank).
  """
  if not faults:
    raise ValueError("fault diagnosis needs at least one fault")
  trials = cfg.faults
  dcfg, noise, fault_time, seed = trials.diagnosis, trials.noise, trials.fault_time, cfg.seed
  calibration = holdout = trials.intact_episodes
  # A fault episode runs on for the ranking windows; an intact one only over the span the
  # detector watches (its calibration and false alarms read no further).
  episode = ro.EpisodeConfig(seconds=fault_time + dcfg.watch_s + max(map(dcfg.window_of, sensor_sets)),
                             control_substeps=cfg.control_substeps, samples=1)
  watch = dataclasses.replace(episode, seconds=fault_time + dcfg.watch_s)
  dt = episode.control_dt(robot.timestep)
  steps = episode.control_steps(robot.timestep)
  watched = watch.control_steps(robot.timestep)  # residual steps the detector sees
  windows = {s: dg.window_steps(dcfg, dt, s) for s in sensor_sets}
  jitter = cfg.detection
  mismatch = mm.draw(robot, trials.mismatch, seed)

  sensor_noise = {"noise": noise, "noise-free": pl.NOISE_FREE}
  episodes = calibration + holdout
  two_levels = "noise-free" in levels and "noise" in levels
  total = episodes * (1 + two_levels) + len(faults) * len(levels) + 3  # plant episodes, 2 trackings, bank
  done = [0]
  drawn = itertools.count()  # the plant episodes' random streams

  def step(text):
    done[0] += 1
    if progress is not None:
      progress(Step(done[0], total, text))

  def plant_run(fault, sensors, span):
    """The next plant episode, ``span`` long, from its own random stream (its start and its
    noise, step by step: the same first seconds whatever the episode's length)."""
    check_stop()
    rng = np.random.default_rng([seed, next(drawn)])
    q0 = perturbed_pose(robot, rng, jitter.joint_noise_deg, jitter.yaw_noise_deg)
    log = pl.run(robot, genome, cfg.controller, span, fault, fault_time, sensors, rng, start_qpos=q0,
                 mismatch=mismatch)
    step(f"plant episode {done[0] + 1} of {total - 3}")
    return log

  intact_logs = [plant_run(None, noise, watch) for _ in range(episodes)]
  trials = [(f, level) for f in faults for level in levels]
  fault_logs = [plant_run(f, sensor_noise[level], episode) for f, level in trials]
  # Noise-free intact episodes last, so that the noisy ones and the faults' starts are
  # those of a run without them.
  calibrated = ["noise", "noise-free"] if two_levels else ["noise"]
  if two_levels:
    intact_logs += [plant_run(None, pl.NOISE_FREE, watch) for _ in range(episodes)]
  first = {"noise": 0, "noise-free": episodes}  # each level's intact episodes in intact_logs
  ch = pl.Channels.of(robot)
  self_model = self_model_backend(cfg.backend)
  tracker = observer.Tracker(robot, cfg.control_substeps, dcfg.resync_every, cfg.controller.touch_threshold,
                             backend=self_model)
  bank = dg.Bank.of(robot, dg.hypotheses(robot, dcfg.weak_factor))

  def tracked_by_the_self_model(logs, what):
    """Observations, motor targets, the intact self-model's tracking (diagnosis.track_intact),
    and per sensor set the residuals over the watched span."""
    obs, ctrl = np.stack([x.obs for x in logs]), np.stack([x.ctrl for x in logs])
    tracked = dg.track_intact(tracker, bank, obs, ctrl, dcfg.detector_gain, dcfg.torso_resync_every, sensor_sets)
    step(f"{what} tracked by the self-model")
    resid = {sensors: residuals.residuals(obs[:, :watched + 1], tracked[sensors][0][:, :watched], ch)
             for sensors in sensor_sets}
    return obs, ctrl, tracked, resid

  intact_obs, _, _, intact_resid = tracked_by_the_self_model(intact_logs, "intact episodes")
  obs, ctrl, tracked, fault_resid = tracked_by_the_self_model(fault_logs, "fault episodes")
  # The feet's silence over the watched span: the plant's touch readings alone, no self-model.
  intact_silent, fault_silent = (residuals.silence(o[:, :watched + 1, ch.touch], dt) for o in (intact_obs, obs))
  cal, false_alarms, alarms = {}, {}, {}  # keyed (level, sensor set); alarms of the fault trials
  for level in calibrated:
    for sensors, r in intact_resid.items():
      i = first[level]
      cal[level, sensors] = c = residuals.calibrate(r[i:i + calibration], robot, sensors, dcfg,
                                                    sensor_noise[level].encoder_rad, dt,
                                                    intact_silent[i:i + calibration])
      alarms[level, sensors] = residuals.first_alarm(
          residuals.detector(fault_resid[sensors], c, fault_silent), c.threshold)
      held = residuals.first_alarm(residuals.detector(r[i + calibration:i + episodes], c,
                                                      intact_silent[i + calibration:i + episodes]),
                                   c.threshold) >= 0
      false_alarms[_calibration_name(level, sensors)] = {"rate": float(np.mean(held)), "episodes": holdout,
                                                         "alarms": int(held.sum())}
  judged = {level: level if level in calibrated else "noise" for level in levels}  # whose calibration

  # The bank, from each detected fault's alarm on, over each sensor set's window.
  ranked, locked_deg, still = {}, {}, {}  # keyed (trial, sensor set)
  for sensors, window in windows.items():
    jobs = []  # (sequence, sensor set, window start, calibration), trials in order
    for t, (log, (_, level)) in enumerate(zip(fault_logs, trials)):
      a = alarms[judged[level], sensors][t]
      if a >= log.fault_step - 1:
        jobs.append((t, sensors, min(a + 1, steps - window), cal[judged[level], sensors]))
    scores, angles, spread = dg.score_bank(tracker, bank, obs, ctrl, jobs, tracked, window, dcfg.bank_gain,
                                           dcfg.lock_refinements, dg.onset_steps(dcfg, dt), dcfg.torso_resync_every)
    stops = dg.at_stop(robot, angles)
    for b, (t, *_) in enumerate(jobs):
      key = (t, sensors)
      locked_deg[key] = np.degrees(angles[b])
      still[key] = spread[b] < dcfg.still_factor if sensors == "all" else None
      ranked[key] = dg.rank(scores[b], bank.names, still[key], stops[b])
  step("hypotheses scored")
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
    for sensors in sensor_sets:
      a = alarms[judged[level], sensors][t]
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
  settings = {"fault_time_s": fault_time, "episode_s": episode.seconds, "intact_episode_s": watch.seconds,
              "watch_s": dcfg.watch_s,
              "window_s": dcfg.window_s, "torso_window_s": dcfg.torso_window_s,
              "resync_every": dcfg.resync_every, "torso_resync_every": dcfg.torso_resync_every,
              "torso_onset_s": dcfg.torso_onset_s, "torso_onset_step_s": dcfg.torso_onset_step_s,
              "drift": dcfg.drift, "margin": dcfg.margin, "silence_margin": dcfg.silence_margin,
              "persist_s": dcfg.persist_s, "persist_quantile": dcfg.persist_quantile,
              "detector_gain": dcfg.detector_gain, "bank_gain": dcfg.bank_gain,
              "lock_slack_rad": dcfg.lock_slack_rad,
              "lock_refinements": dcfg.lock_refinements, "still_factor": dcfg.still_factor,
              "offsets": dcfg.offsets,
              "calibration_episodes": calibration, "holdout_episodes": holdout,
              "hypotheses": bank.names, "self_model": self_model, "noise": dataclasses.asdict(noise), "seed": seed,
              "mismatch": None if mismatch is None else mismatch.to_dict()}
  return DiagnosisResult(rows=rows, false_alarms=false_alarms, settings=settings,
                         calibration={_calibration_name(*key): c for key, c in cal.items()})


def _calibration_name(level: str, sensors: str) -> str:
  """"all", "torso" (noisy), "all, noise-free", "torso, noise-free"."""
  return sensors if level == "noise" else f"{sensors}, {level}"
