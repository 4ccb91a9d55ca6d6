"""Fault diagnosis by a bank of hypotheses, from the alarm on.

Diagnosis runs every hypothesis
(intact, each joint lost, limp, locked and weak) from the alarm on, in one batched
program, and ranks them by the summed statistic over a window: the negative
log-likelihood of the observations under Gaussian residuals, up to a constant. A
locked hypothesis locks its joint at the mean of that joint's encoder readings over the
window, moved by its own encoder's mean residual there and run again (the readings sit
off the lock angle by how the joint rests and bends in its lock, an offset the hypothesis
reads again), does not re-synchronise it (a noisy reading would throw
it against its own lock) and predicts its encoder to within the encoder's noise and the
lock's slack, not the intact spread. Then the encoders decide between the kinds of
fault of a joint: one that did not move over the window is locked (on its stop, limp),
and a locked hypothesis whose encoder moved is ruled out (:func:`rank`).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np

from mjx_recover.config.parts import DiagnosisConfig
from mjx_recover.sim import damage as dmg
from mjx_recover.faults.plant import Channels
from mjx_recover.sim.robot import Robot
from mjx_recover.faults.observer import SENSOR_SETS, Tracker
from mjx_recover.faults.residuals import residuals, statistic


def hypotheses(robot: Robot, weak_factor: float = 0.5) -> list[dmg.Damage]:
  """Intact, then each joint lost, limp, locked and weak: 1 + 4 J. A locked hypothesis'
  angle is set from the readings later; until then it is the joint's rest angle, moved into
  its range (a robot whose range excludes its rest angle has no legal 0 either)."""
  out = [dmg.INTACT]
  for kind in ("lost", "limp", "locked", "weak"):
    for j in robot.spec.joints:
      value = {"locked": _rest_deg(robot, j.number), "weak": weak_factor}.get(kind)
      out.append(dmg.Damage((dmg.Fault(kind, j.number, value),)))
  return out


def _rest_deg(robot: Robot, joint: int) -> float:
  """Joint ``joint``'s rest angle (its ``qpos0``) inside its range, in degrees."""
  rest = robot.mj_model.qpos0[robot.joint_qpos[joint - 1]]
  return float(math.degrees(float(dmg.seizable(robot, joint, rest))))


def hypothesis_name(damage: dmg.Damage) -> str:
  """A hypothesis' name without a locked joint's angle (it is the observed one)."""
  if damage.faults and damage.faults[0].kind == "locked":
    return f"locked:{damage.faults[0].joint}"
  return damage.name


class Bank(NamedTuple):
  """Hypotheses as stacked per-scenario values (leading axis H)."""

  names: list[str]
  fields: dict  # {name: (H, ...)}
  encoder_mask: np.ndarray  # (H, J) 0 where the hypothesis' encoder reads 0 (lost)
  touch_mask: np.ndarray  # (H, F)
  locked_joint: np.ndarray  # (H,) paper number of the locked joint, 0 for none

  @classmethod
  def of(cls, robot: Robot, damages: list[dmg.Damage]) -> Bank:
    scenarios = [dmg.scenario(robot, d) for d in damages]
    enc = np.ones((len(damages), robot.num_joints), np.float32)
    locked = np.zeros(len(damages), np.int32)
    for h, d in enumerate(damages):
      for f in d.faults:
        if f.kind == "lost":
          enc[h, [j - 1 for j in dmg.lost_joints(robot, f.joint)]] = 0.0
        if f.kind == "locked":
          locked[h] = f.joint
    return cls(names=[hypothesis_name(d) for d in damages],
               fields={k: np.stack([s.fields[k] for s in scenarios]) for k in dmg.FIELDS},
               encoder_mask=enc, touch_mask=np.stack([s.touch_mask for s in scenarios]),
               locked_joint=locked)

  def locked_at(self, robot: Robot, angles: np.ndarray) -> dict:
    """Fields (E, H, ...) with each locked hypothesis at ``angles`` (E, J) rad."""
    e = angles.shape[0]
    fields = {k: np.repeat(v[None], e, axis=0) for k, v in self.fields.items()}
    jr = fields["jnt_range"]
    for h, joint in enumerate(self.locked_joint):
      if joint:
        jid = dmg.joint_id(robot, joint)
        a = dmg.seizable(robot, joint, angles[:, joint - 1])
        jr[:, h, jid] = np.stack([a - dmg.LOCK_WIDTH, a + dmg.LOCK_WIDTH], -1)
    return fields


def track_intact(tracker: Tracker, bank: Bank, obs: np.ndarray, ctrl: np.ndarray, gain: float = 0.0,
                 torso_every: int | None = None, sensor_sets: tuple = SENSOR_SETS) -> dict:
  """The intact hypothesis (``bank``'s first) following every sequence, with each sensor set.

  The sets run in one program (whether the encoders re-synchronise, and how often, are
  inputs): every sensor ("all") at the tracker's interval, the torso and touch sensors
  ("torso") every ``torso_every`` control steps (None: the tracker's too).

  Returns:
    {sensor set: (predictions (E, L, D), qpos (E, L, nq), qvel (E, L, nv))} for each of ``sensor_sets``.
  """
  m = tracker.robot.mj_model
  n, k = len(obs), len(sensor_sets)
  every = np.repeat([tracker.resync_every if s == "all" else torso_every or tracker.resync_every
                     for s in sensor_sets], n)
  encoders = np.repeat([[s == "all"] for s in sensor_sets], n, 0) & np.ones(tracker.robot.num_joints, bool)
  out = tracker({key: np.repeat(v[:1], k * n, 0) for key, v in bank.fields.items()},
                np.repeat(bank.encoder_mask[:1], k * n, 0), np.repeat(bank.touch_mask[:1], k * n, 0),
                np.broadcast_to(m.qpos0, (k * n, m.nq)), np.zeros((k * n, m.nv)),
                np.concatenate([ctrl] * k), np.concatenate([obs] * k), encoders, gain, every)
  return {sensors: tuple(a[i * n:(i + 1) * n] for a in out) for i, sensors in enumerate(sensor_sets)}


def score_bank(tracker: Tracker, bank: Bank, obs: np.ndarray, ctrl: np.ndarray, jobs: list, tracked: dict,
               window: int, gain: float = 1.0, refinements: int = 1, torso_onsets: tuple = (0,),
               torso_every: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """:func:`_score_jobs`, a torso-only job from each of several starts.

  Without encoders a hypothesis' joints are the self-model's own from the window's start
  on, so a window that starts after the fault has struck starts each hypothesis from
  joints the fault has already moved. So each job of the torso set is also scored from
  ``torso_onsets`` control steps before its start (the fault's onset is unknown; the
  alarm comes after it): each hypothesis scores its lowest, over those starts, summed
  statistic minus the intact hypothesis' from the same start (a generalised likelihood
  ratio against the intact robot over the onset); the intact hypothesis scores 0. A
  locked hypothesis' angle is the one of its best start. Jobs with every sensor are
  scored from their start only. Returns what :func:`_score_jobs` returns.
  """
  expanded = [(b, (i, s, t, c)) for b, (i, s, t0, c) in enumerate(jobs)
              for t in (sorted({max(1, t0 - k) for k in torso_onsets}) if s == "torso" else [t0])]
  if len(expanded) == len(jobs):
    return _score_jobs(tracker, bank, obs, ctrl, jobs, tracked, window, gain, refinements, torso_every)
  scores, angles, spread = _score_jobs(tracker, bank, obs, ctrl, [job for _, job in expanded], tracked, window,
                                       gain, refinements, torso_every)
  which = np.array([b for b, _ in expanded])
  first = np.array([np.flatnonzero(which == b)[0] for b in range(len(jobs))])
  out_scores, out_angles = scores[first], angles[first]  # a job of one start keeps its own
  for b in range(len(jobs)):
    rows = np.flatnonzero(which == b)
    if len(rows) > 1:
      ratio = scores[rows] - scores[rows, :1]  # (starts, H), against the intact hypothesis (the bank's first)
      best = ratio.argmin(0)
      out_scores[b] = ratio[best, np.arange(len(bank.names))]
      for k, joint in enumerate(bank.locked_joint):
        if joint:
          out_angles[b, joint - 1] = angles[rows[best[k]], joint - 1]
  return out_scores, out_angles, spread[first]


def _score_jobs(tracker: Tracker, bank: Bank, obs: np.ndarray, ctrl: np.ndarray, jobs: list, tracked: dict,
                window: int, gain: float = 1.0, refinements: int = 1, torso_every: int | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Every hypothesis over ``window`` control steps of each job, in one batched program.

  Args:
    jobs: (sequence index, sensor set, window start, Calibration) each; the hypotheses
      start from the intact self-model's state (``tracked``, from :func:`track_intact`)
      there, and the calibration's scales normalise their residuals (a locked
      hypothesis' own joint encoder: the calibration's ``lock_scale``).
    gain: the observer's velocity correction while the hypotheses follow the window.
    refinements: how many times a locked hypothesis' angle is corrected by its own
      encoder's mean residual and the hypothesis run again (with encoders).
    torso_every: control steps between the torso-only jobs' re-synchronisations (None:
      the tracker's, as the jobs with every sensor): each one puts the torso where the
      noisy observation says and kicks the unseen velocities by the observer's
      correction, so re-synchronising less often carries less of the noise into the
      prediction while the torso alone keeps the self-model on the plant.

  Returns:
    Scores (B, H), the summed statistic (lower is likelier); the joint angles (B, J)
    rad that the locked hypotheses were locked at (encoders, or with the torso-only
    set the self-model's estimate); and the spread (B, J) of each encoder's readings
    over the window in units of the calibration's ``lock_scale`` (inf without encoders).
  """
  robot, h = tracker.robot, len(bank.names)
  ch = Channels.of(robot)
  if not jobs:
    return np.zeros((0, h)), np.zeros((0, robot.num_joints)), np.zeros((0, robot.num_joints))
  qs = np.stack([tracked[s][1][i, t0 - 1] for i, s, t0, _ in jobs])
  vs = np.stack([tracked[s][2][i, t0 - 1] for i, s, t0, _ in jobs])
  # A locked joint's angle: with encoders, the mean of its readings over the window (the
  # likeliest angle of a joint that does not move, a nuisance parameter fitted to the
  # same data it is scored on); without, the self-model's estimate at the window's start.
  angles = np.stack([obs[i, t0:t0 + window + 1, ch.encoders].mean(0) if s == "all" else q[robot.joint_qpos]
                     for (i, s, t0, _), q in zip(jobs, qs)])
  wobs = np.stack([obs[i, t0:t0 + window + 1] for i, _, t0, _ in jobs])
  wctrl = np.stack([ctrl[i, t0:t0 + window] for i, _, t0, _ in jobs])
  encoders = np.array([s == "all" for _, s, _, _ in jobs])
  every = np.where(encoders, tracker.resync_every, torso_every or tracker.resync_every)

  def predict(hyp: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Residuals (len(rows), len(hyp), window, D) of the hypotheses ``hyp`` on the jobs
    ``rows``, locked ones at ``angles``."""
    n, b = len(hyp), len(rows)
    fields = {k: v[:, hyp].reshape((-1,) + v.shape[2:]) for k, v in bank.locked_at(robot, angles[rows]).items()}
    qh = np.repeat(qs[rows, None], n, axis=1)
    vh = np.repeat(vs[rows, None], n, axis=1)
    sync = np.repeat(encoders[rows, None, None], n, 1) & np.ones((1, n, robot.num_joints), bool)
    for k, joint in enumerate(bank.locked_joint[hyp]):
      if joint:
        # A locked hypothesis starts with its joint still at the lock angle, and the
        # encoders do not re-synchronise that joint (a noisy reading would throw it
        # against its own lock, about a millimetre-radian wide).
        qh[:, k, robot.joint_qpos[joint - 1]] = angles[rows, joint - 1]
        vh[:, k, robot.joint_dof[joint - 1]] = 0.0
        sync[:, k, joint - 1] = False
    rep = functools.partial(np.repeat, repeats=n, axis=0)
    pred = tracker(fields, np.tile(bank.encoder_mask[hyp], (b, 1)), np.tile(bank.touch_mask[hyp], (b, 1)),
                   qh.reshape(b * n, -1), vh.reshape(b * n, -1), rep(wctrl[rows]), rep(wobs[rows]),
                   sync.reshape(b * n, -1), gain, rep(every[rows]))[0]
    return residuals(rep(wobs[rows]), pred, ch).reshape(b, n, window, -1)

  r = predict(np.arange(h), np.arange(len(jobs)))
  # The readings' mean is not the lock angle: the joint rests against one side of its
  # lock, and bends against it under load. A locked hypothesis at angle a reads a plus
  # that same offset, so its own encoder's mean residual (observed - predicted) is how
  # far a is off: one Gauss-Newton step on the angle (d prediction / d a = 1), then the
  # locked hypotheses run again there (on the jobs with encoders: the others have no reading).
  locked, seen = np.flatnonzero(bank.locked_joint), np.flatnonzero(encoders)
  offset = np.stack([c.offset for *_, c in jobs])  # (jobs, components): the intact residuals' mean
  for _ in range(refinements if len(seen) and len(locked) else 0):
    for k in locked:
      e = ch.encoders.start + bank.locked_joint[k] - 1
      angles[seen, e - ch.encoders.start] += r[seen, k, :, e].mean(-1) - offset[seen, e]
    r[np.ix_(seen, locked)] = predict(locked, seen)
  scores = []
  for k, (_, sensors, _, c) in enumerate(jobs):
    scale = np.repeat(c.scale[None], h, 0)
    if sensors == "all":
      for i, joint in enumerate(bank.locked_joint):
        if joint:
          scale[i, ch.encoders.start + joint - 1] = c.lock_scale
    scores.append(statistic(r[k] - c.offset, scale[:, None], c.use, log_scale=c.scale).sum(-1))
  spread = np.stack([wobs[k, :, ch.encoders].std(0) / c.lock_scale if s == "all" else np.full(robot.num_joints, np.inf)
                     for k, (_, s, _, c) in enumerate(jobs)])
  return np.stack(scores), angles, spread


def rank(scores: np.ndarray, names: list[str], still: np.ndarray | None = None,
         at_stop: np.ndarray | None = None) -> list[tuple[str, float]]:
  """Hypotheses best first: (name, summed statistic) in ascending score, then what the
  encoders say of stillness.

  ``still`` (J,) marks the joints whose encoder did not move over the window (None: no
  encoders), ``at_stop`` (J,) those resting against an end of their range. A locked
  hypothesis whose joint moved is ruled out: it goes after every other. Unless the best
  hypothesis is then an amputation (a cut wire reads a still 0), a still joint off its
  stop is locked: the likeliest of those locked hypotheses goes first. A joint still on its stop is as much
  a limp joint that fell there as one that seized there, and the two predict alike; a
  joint seizes wherever it is, so the limp one goes first. (The torso's residuals cannot
  tell these apart: the observer drags a limp joint along its encoder, and what is left of
  the self-model's error in the torso's prediction is larger than a limp and a locked
  joint differ by; at the default noise, ranking by score alone made half of the
  locked joints limp.)
  """
  order = list(np.argsort(scores, kind="stable"))
  if still is not None:
    moved = {names.index(f"locked:{j + 1}") for j in np.flatnonzero(~still)}
    order = [i for i in order if i not in moved] + [i for i in order if i in moved]

  def first(name):
    order.remove(names.index(name))
    order.insert(0, names.index(name))

  kind, _, rest = names[order[0]].partition(":")
  if still is not None and kind != "lost":
    at_stop = np.zeros_like(still) if at_stop is None else at_stop
    seized = [f"locked:{j + 1}" for j in np.flatnonzero(still & ~at_stop)]
    if seized:
      first(min(seized, key=lambda name: scores[names.index(name)]))
    elif kind == "locked" and still[int(rest) - 1]:
      first(f"limp:{rest}")
  return [(names[i], float(scores[i])) for i in order]


def at_stop(robot: Robot, angles: np.ndarray, margin_rad: float = math.radians(1.0)) -> np.ndarray:
  """(..., J) whether each joint angle (..., J) is within ``margin_rad`` of an end of its range."""
  m = robot.mj_model
  ids = [m.joint(j.name).id for j in robot.spec.joints]
  lo, hi = m.jnt_range[ids, 0], m.jnt_range[ids, 1]
  return (angles < lo + margin_rad) | (angles > hi - margin_rad)


def window_steps(cfg: DiagnosisConfig, control_dt: float, sensors: str = "all") -> int:
  """Control steps the bank ranks the hypotheses of sensor set ``sensors`` over."""
  return max(1, int(math.ceil(cfg.window_of(sensors) / control_dt)))


def onset_steps(cfg: DiagnosisConfig, control_dt: float) -> tuple[int, ...]:
  """Control steps before a torso-only job's start from which it is also scored (0 first)."""
  step = max(1, int(round(cfg.torso_onset_step_s / control_dt)))
  return tuple(range(0, int(round(cfg.torso_onset_s / control_dt)) + 1, step))
