"""Fault detection by residuals against the self-model, and diagnosis by a bank of hypotheses.

The self-model (batched MJX) follows the plant (:mod:`mjx_recover.plant`) through its
observations. Every ``resync_every`` control steps it is re-synchronised to the
observed state: the torso pose from motion capture and the IMU, the torso's angular
velocity from the gyro, and (with every sensor) the joint angles from the encoders.
What is not observed (the torso's linear velocity, the joint velocities, and with the
torso-only sensor set the joint angles) it carries over from its own prediction,
corrected as an observer can: each velocity gains ``gain`` x (observed - predicted
position) / the interval since the last re-synchronisation (detection: none, the
hypothesis bank: 1, a finite-difference estimate). Between
re-synchronisations it predicts every observation from the motor targets the robot
really sent. The default re-synchronises every control step (20 ms). A noisy
re-synchronisation is itself a perturbation, and the reflex gait amplifies it: on intact
noisy runs the hip encoders' residual spread is 12-14 mrad re-synchronised every step,
14-17 every 2, 21-30 every 5 and 31-46 every 10 (the encoders' own noise is 2 mrad),
while a broken joint's residual is already 0.1-0.4 rad within a second. Every step is
where the spread is smallest: on the seeds it was chosen on (2, 4) every noisy fault was
then detected within 1 s (48 of 48, against 46 every 5 steps); on four others, 94 of 96
with the CUSUM alone, and 120 of 120 on five seeds with the persistence statistic below
(benchmarks/RESULTS.md).

A residual is observation minus prediction, per sensor component (a quaternion's as a
rotation vector), divided by that component's residual spread on intact runs (the
sensor noise carried through the re-synchronisation plus what remains of the
self-model's error), so that its square is 1 on average for the intact robot.
Detection watches two statistics of each component's square: a one-sided CUSUM,
``g = max(0, g + z^2 - 1 - drift)``, which catches a large change at once, and the 40th
percentile of the last 0.6 s, which catches a steady moderate one (a limp hip) that the
CUSUM's level, set by the intact robot's short bursts, lets through for over a second.
An alarm is raised when one of them passes ``margin`` x its own largest value over intact
calibration episodes. Diagnosis runs every hypothesis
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

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjx_recover.sim import damage as dmg
from mjx_recover.faults.plant import Channels
from mjx_recover.sim.robot import Robot

SENSOR_SETS = ("all", "torso")  # every sensor; torso pose, IMU and touch only (no encoders)
BATCH = 64  # (hypothesis, sequence) pairs per compiled call of the self-model
SCALE_FLOOR = 1e-4  # residual spreads below this are taken as this (noise-free calibration)


@dataclasses.dataclass(frozen=True)
class DiagnosisConfig:
  """Settings of detection and diagnosis.

  Attributes:
    resync_every: control steps between re-synchronisations to the observed state (1:
      every step, the smallest intact residual spread with noise; module docstring).
    detector_gain, bank_gain: how much of a re-synchronisation's position correction
      (observed - predicted, over the interval since the last one) is added to the
      velocities the sensors do not see (the torso's linear velocity and the joints'),
      while detecting and while ranking hypotheses. 0 carries them over from the
      prediction unchanged; 1 is a finite-difference estimate. The correction carries
      the position noise into the velocities: it widens the intact residual spread that
      detection is calibrated on (with the default noise it missed two more limp faults
      of 48) while the bank, whose right hypothesis it brings closer to the plant,
      ranks better with it.
    lock_slack_rad: how far a locked joint's encoder may stray from the locked
      hypothesis' prediction beyond the encoder's noise (the joint bends against its
      soft lock under load): with the noise, the residual spread a locked hypothesis
      scores its own joint's encoder with.
    lock_refinements: how many times a locked hypothesis' angle is moved by its own
      encoder's mean residual over the window and the hypothesis run again
      (:func:`score_bank`; with encoders). Over seed 7's 16 seized joints the readings'
      mean sat 0.147 deg from the seized angle on average, one step 0.034, three 0.032:
      what is left is where the joint sits in its own lock (benchmarks/RESULTS.md).
    still_factor: an encoder whose readings over the ranking window spread less than
      this x the lock's residual spread reads a still joint, which :func:`rank` takes as
      locked (or, on its stop, limp).
    drift: CUSUM drift ``k``: how far above its intact mean the statistic must sit to
      accumulate.
    margin: a component alarms when its CUSUM passes margin x its largest value over the
      calibration episodes (each component its own level: one threshold for all of
      them was set by the worst-tailed components, the hip encoders, and left limp and
      locked hips detected 1-2.5 s late). Re-synchronised every 5 steps, 2.5 on seeds 2
      and 4 detected 46 of 48 noisy faults within 1 s, against 41; every step, 2.0 and
      2.5 both detect 48 of 48 there with no false alarm, and 2.0 sooner (mean 0.14 s
      against 0.18 s). The levels are maxima over the calibration episodes: from 10
      episodes of a tiny gait they sit too low (40 % false alarms at 2.0, 10 % at 3.0);
      from 30, none.
    persist_s, persist_quantile: the second detector of every component: the
      ``persist_quantile`` quantile of its squared normalised residual over the last
      ``persist_s`` seconds, alarming at ``margin`` x its largest value over the
      calibration episodes (0 s: CUSUM only). It passes its level only when a
      ``1 - persist_quantile`` share of the window is raised, so the intact self-model's
      short bursts with noise (6-17 control steps of up to 15 sigma in a hip encoder),
      which set the CUSUM's level, do not reach it, while a limp joint's steady excess
      does. On the noisy episodes of six seeds (each 100 intact calibration, 100 intact
      hold-out and 24 faulty episodes) every fault then alarmed within 1 s (against 142
      of 144 with the CUSUM alone: two limp front-right hips), at no more false alarms
      (1 of 600 hold-out episodes either way). 0.6 s and 0.4 from a grid of 0.4-1.0 s x
      0.2-0.6 (benchmarks/RESULTS.md).
    window_s: seconds after the alarm over which the hypotheses are ranked.
    weak_factor: the motor strength of the "weak" hypotheses.
  """

  resync_every: int = 1
  detector_gain: float = 0.0
  bank_gain: float = 1.0
  lock_slack_rad: float = 0.005
  lock_refinements: int = 1
  still_factor: float = 3.0
  drift: float = 1.0
  margin: float = 2.0
  persist_s: float = 0.6
  persist_quantile: float = 0.4
  window_s: float = 2.0
  weak_factor: float = 0.5

  def __post_init__(self):
    if not isinstance(self.resync_every, int) or self.resync_every < 1:
      raise ValueError(f"resync_every must be a whole number >= 1, got {self.resync_every!r}")
    if not isinstance(self.lock_refinements, int) or self.lock_refinements < 0:
      raise ValueError(f"lock_refinements must be a whole number >= 0, got {self.lock_refinements!r}")
    if not (self.drift >= 0 and self.margin >= 1 and self.window_s > 0 and self.weak_factor >= 0
            and min(self.detector_gain, self.bank_gain) >= 0 and self.lock_slack_rad > 0
            and self.still_factor >= 0 and self.persist_s >= 0 and 0 <= self.persist_quantile <= 1):
      raise ValueError("drift must be >= 0, margin >= 1, window_s > 0, weak_factor >= 0, the gains >= 0, "
                       "lock_slack_rad > 0, still_factor >= 0, persist_s >= 0 and persist_quantile in [0, 1]")


def hypotheses(robot: Robot, weak_factor: float = 0.5) -> list[dmg.Damage]:
  """Intact, then each joint lost, limp, locked (angle set later) and weak: 1 + 4 J."""
  out = [dmg.INTACT]
  for kind in ("lost", "limp", "locked", "weak"):
    value = {"locked": 0.0, "weak": weak_factor}.get(kind)
    out += [dmg.Damage((dmg.Fault(kind, j.number, value),)) for j in robot.spec.joints]
  return out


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


@dataclasses.dataclass(frozen=True)
class _Index:
  """Static indices of the robot the tracking program gathers with."""

  root_qpos: tuple[int, ...]
  root_dof: int
  joint_qpos: tuple[int, ...]
  joint_dof: tuple[int, ...]
  actuators: tuple[int, ...]
  touch_adr: tuple[int, ...]
  channels: Channels
  substeps: int
  resync_every: int
  touch_threshold: float
  interval: float  # s between re-synchronisations

  @classmethod
  def of(cls, robot: Robot, substeps: int, resync_every: int, touch_threshold: float) -> _Index:
    m = robot.mj_model
    root = int(np.flatnonzero(m.jnt_qposadr == robot.root_qpos[0])[0])
    interval = resync_every * substeps * float(m.opt.timestep)
    return cls(tuple(int(i) for i in robot.root_qpos), int(m.jnt_dofadr[root]),
               tuple(int(i) for i in robot.joint_qpos), tuple(int(i) for i in robot.joint_dof),
               tuple(int(i) for i in robot.actuator_ids), tuple(int(i) for i in robot.touch_adr),
               Channels.of(robot), substeps, resync_every, touch_threshold, interval)


def _track(model: mjx.Model, data0: mjx.Data, fields: dict, encoder_mask, touch_mask, qpos0, qvel0,
           ctrl, obs, sync_joints, velocity_gain, idx: _Index) -> tuple[jax.Array, jax.Array, jax.Array]:
  """One hypothesis following one observation sequence: predictions (L, D), and the
  self-model's qpos (L, nq) and qvel (L, nv) after each control step."""
  m = dmg.apply(model, fields)
  ch = idx.channels
  root, joints, act = np.array(idx.root_qpos), np.array(idx.joint_qpos), np.array(idx.actuators)
  linear = np.arange(idx.root_dof, idx.root_dof + 3)
  gyro = np.arange(idx.root_dof + 3, idx.root_dof + 6)
  joint_dof = np.array(idx.joint_dof)

  def sync(d, o, gain):
    # The observed pose replaces the predicted one; the unobserved velocities (torso
    # linear, joints) are corrected by what the prediction missed since the last
    # synchronisation, gain x (observed - predicted) / interval (none at the start).
    quat = o[ch.quaternion] / jnp.linalg.norm(o[ch.quaternion])
    missed_xyz = o[ch.position] - d.qpos[root[:3]]
    missed_joints = jnp.where(sync_joints, o[ch.encoders] - d.qpos[joints], 0.0)
    qpos = d.qpos.at[root].set(jnp.concatenate([o[ch.position], quat]))
    qpos = qpos.at[joints].add(missed_joints)
    qvel = d.qvel.at[gyro].set(o[ch.gyro]).at[linear].add(gain * missed_xyz)
    return d.replace(qpos=qpos, qvel=qvel.at[joint_dof].add(gain * missed_joints))

  def step(carry, x):
    d, k = carry
    u, o = x
    gain = jnp.where(k > 0, velocity_gain / idx.interval, 0.0)
    d = jax.lax.cond(k % idx.resync_every == 0, sync, lambda d, o, g: d, d, o, gain)
    d = d.replace(ctrl=d.ctrl.at[act].set(u))
    d, _ = jax.lax.scan(lambda d, _: (mjx.step(m, d), None), d, None, length=idx.substeps)
    touch = (d.sensordata[np.array(idx.touch_adr)] * touch_mask > idx.touch_threshold).astype(jnp.float32)
    pred = jnp.concatenate([d.qpos[joints] * encoder_mask, d.qpos[root], d.qvel[gyro], touch])
    return (d, k + 1), (pred, d.qpos, d.qvel)

  d = data0.replace(qpos=qpos0, qvel=qvel0)
  _, out = jax.lax.scan(step, (d, 0), (ctrl, obs[:-1]))
  return out


class Tracker:
  """The batched self-model: many (hypothesis, observation sequence) pairs in one program.

  Pairs run in chunks of ``batch`` (the last one padded), so that every call of one
  window length runs one compiled program: XLA:CPU in jaxlib 0.10.2 hangs on some
  larger batch shapes of MJX programs (README, known issues); 64 runs.
  """

  def __init__(self, robot: Robot, substeps: int, resync_every: int, touch_threshold: float,
               batch: int = BATCH):
    self.robot, self.batch = robot, batch
    self.idx = _Index.of(robot, substeps, resync_every, touch_threshold)
    self.model = mjx.put_model(robot.mj_model, device=jax.local_devices()[0])
    self.data0 = dmg.scenario(robot, dmg.INTACT).data0
    batched = jax.vmap(functools.partial(_track, idx=self.idx), in_axes=(None, None, 0, 0, 0, 0, 0, 0, 0, 0, None))
    self._run = jax.jit(batched)

  def __call__(self, fields: dict, encoder_mask, touch_mask, qpos0, qvel0, ctrl, obs, sync_joints,
               gain: float = 0.0):
    """Predictions (N, L, D), qpos (N, L, nq), qvel (N, L, nv) for N pairs; every
    argument has a leading N axis.

    ``obs`` (N, L + 1, D) are the observations from the window's start; ``ctrl``
    (N, L, nu) the motor targets sent; ``sync_joints`` (N, J) which joints the
    encoders re-synchronise (every joint with the "all" sensor set, none with "torso";
    a locked hypothesis keeps its locked joint at the lock angle); ``gain`` the
    observer's velocity correction (:class:`DiagnosisConfig`), one for every pair.
    """
    args = (fields, encoder_mask, touch_mask, qpos0, qvel0, ctrl, obs, sync_joints)
    n = len(sync_joints)
    outs = []
    for start in range(0, n, self.batch):  # one compiled shape: chunks, the last one padded
      idx = np.minimum(np.arange(start, start + self.batch), n - 1)
      *floats, sync = jax.tree.map(lambda a: np.asarray(a)[idx], args)
      floats = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), floats)
      out = self._run(self.model, self.data0, *floats, jnp.asarray(sync, bool), jnp.float32(gain))
      outs.append(jax.tree.map(lambda a: np.asarray(a)[:n - start], out))
    return tuple(np.concatenate(x) for x in zip(*outs))


def track_intact(tracker: Tracker, bank: Bank, obs: np.ndarray, ctrl: np.ndarray, gain: float = 0.0) -> dict:
  """The intact hypothesis (``bank``'s first) following every sequence, with each sensor set.

  Both sets run in one program (whether the encoders re-synchronise is an input).

  Returns:
    {sensor set: (predictions (E, L, D), qpos (E, L, nq), qvel (E, L, nv))}.
  """
  m = tracker.robot.mj_model
  n = len(obs)
  both = tracker({k: np.repeat(v[:1], 2 * n, 0) for k, v in bank.fields.items()},
                 np.repeat(bank.encoder_mask[:1], 2 * n, 0), np.repeat(bank.touch_mask[:1], 2 * n, 0),
                 np.broadcast_to(m.qpos0, (2 * n, m.nq)), np.zeros((2 * n, m.nv)),
                 np.concatenate([ctrl, ctrl]), np.concatenate([obs, obs]),
                 np.repeat([[True], [False]], n, 0) & np.ones(tracker.robot.num_joints, bool), gain)
  return {sensors: tuple(a[i * n:(i + 1) * n] for a in both) for i, sensors in enumerate(SENSOR_SETS)}


def score_bank(tracker: Tracker, bank: Bank, obs: np.ndarray, ctrl: np.ndarray, jobs: list, tracked: dict,
               window: int, gain: float = 1.0, refinements: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Every hypothesis over ``window`` control steps of each job, in one batched program.

  Args:
    jobs: (sequence index, sensor set, window start, Calibration) each; the hypotheses
      start from the intact self-model's state (``tracked``, from :func:`track_intact`)
      there, and the calibration's scales normalise their residuals (a locked
      hypothesis' own joint encoder: the calibration's ``lock_scale``).
    gain: the observer's velocity correction while the hypotheses follow the window.
    refinements: how many times a locked hypothesis' angle is corrected by its own
      encoder's mean residual and the hypothesis run again (with encoders).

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
                   sync.reshape(b * n, -1), gain)[0]
    return residuals(rep(wobs[rows]), pred, ch).reshape(b, n, window, -1)

  r = predict(np.arange(h), np.arange(len(jobs)))
  # The readings' mean is not the lock angle: the joint rests against one side of its
  # lock, and bends against it under load. A locked hypothesis at angle a reads a plus
  # that same offset, so its own encoder's mean residual (observed - predicted) is how
  # far a is off: one Gauss-Newton step on the angle (d prediction / d a = 1), then the
  # locked hypotheses run again there (on the jobs with encoders: the others have no reading).
  locked, seen = np.flatnonzero(bank.locked_joint), np.flatnonzero(encoders)
  for _ in range(refinements if len(seen) and len(locked) else 0):
    for k in locked:
      joint = bank.locked_joint[k]
      angles[seen, joint - 1] += r[seen, k, :, ch.encoders.start + joint - 1].mean(-1)
    r[np.ix_(seen, locked)] = predict(locked, seen)
  scores = []
  for k, (_, sensors, _, c) in enumerate(jobs):
    scale = np.repeat(c.scale[None], h, 0)
    if sensors == "all":
      for i, joint in enumerate(bank.locked_joint):
        if joint:
          scale[i, ch.encoders.start + joint - 1] = c.lock_scale
    scores.append(statistic(r[k], scale[:, None], c.use, log_scale=c.scale).sum(-1))
  spread = np.stack([wobs[k, :, ch.encoders].std(0) / c.lock_scale if s == "all" else np.full(robot.num_joints, np.inf)
                     for k, (_, s, _, c) in enumerate(jobs)])
  return np.stack(scores), angles, spread


def _quat_error(q_obs: np.ndarray, q_pred: np.ndarray) -> np.ndarray:
  """Rotation vectors (..., 3) of q_obs * conj(q_pred), small-angle (w kept positive)."""
  w1, v1 = q_obs[..., :1], q_obs[..., 1:]
  w2, v2 = q_pred[..., :1], -q_pred[..., 1:]
  w = w1 * w2 - np.sum(v1 * v2, -1, keepdims=True)
  v = w1 * v2 + w2 * v1 + np.cross(v1, v2)
  return 2 * np.sign(np.where(w == 0, 1, w)) * v


def residuals(obs: np.ndarray, pred: np.ndarray, ch: Channels) -> np.ndarray:
  """Components (..., L, J + 3 + 3 + 3 + F) of observation minus prediction.

  ``obs`` (..., L + 1, D) from the window's start, ``pred`` (..., L, D) for steps 1..L.
  """
  o = obs[..., 1:, :]
  return np.concatenate([o[..., ch.encoders] - pred[..., ch.encoders],
                         o[..., ch.position] - pred[..., ch.position],
                         _quat_error(o[..., ch.quaternion], pred[..., ch.quaternion]),
                         o[..., ch.gyro] - pred[..., ch.gyro],
                         o[..., ch.touch] - pred[..., ch.touch]], -1)


def components(robot: Robot, sensors: str) -> np.ndarray:
  """Indices of the residual components a sensor set observes."""
  if sensors not in SENSOR_SETS:
    raise ValueError(f"sensor set must be one of {SENSOR_SETS}, got {sensors!r}")
  j = robot.num_joints
  n = j + 9 + robot.num_feet
  return np.arange(n) if sensors == "all" else np.arange(j, n)


def statistic(r: np.ndarray, scale: np.ndarray, use: np.ndarray, log_scale: np.ndarray | None = None
              ) -> np.ndarray:
  """Per-step statistic (..., L): the mean squared normalised residual of ``use``
  (summed over a window, the negative log-likelihood that ranks hypotheses).

  With ``log_scale`` (the calibration's scales), a component whose ``scale`` differs
  from it adds ``log(scale^2 / log_scale^2)``: the Gaussian likelihood's normaliser, so
  that hypotheses predicting a component with different confidence stay comparable.
  """
  z = r[..., use] / scale[..., use]
  cost = z * z
  if log_scale is not None:
    cost = cost + 2 * np.log(scale[..., use] / log_scale[use])
  return np.mean(cost, -1)


def cusum(s: np.ndarray, drift: float) -> np.ndarray:
  """One-sided CUSUM (..., L) of statistics whose intact mean is 1."""
  g = np.zeros(s.shape[:-1])
  out = np.empty_like(s)
  for t in range(s.shape[-1]):
    g = np.maximum(0.0, g + s[..., t] - 1.0 - drift)
    out[..., t] = g
  return out


class Calibration(NamedTuple):
  """What intact episodes set, for one sensor set and noise level."""

  scale: np.ndarray  # (components,) residual spread
  threshold: float  # alarm level of the detectors (in units of each component's reach)
  use: np.ndarray  # the residual components of this sensor set
  reach: np.ndarray  # (components,) each one's largest CUSUM over the calibration episodes
  # (components,) each one's largest persistence statistic there (ones: none, persist_steps 0)
  persist_reach: np.ndarray
  drift: float  # the CUSUM's drift
  persist_steps: int  # the persistence statistic's window, control steps (0: off)
  persist_quantile: float
  # A locked hypothesis' own joint encoder is predicted to within the encoder's noise and
  # the lock's slack (DiagnosisConfig.lock_slack_rad), not the intact spread.
  lock_scale: float


def detector(r: np.ndarray, cal: Calibration) -> np.ndarray:
  """(..., L) the largest of the per-component detectors, each divided by its reach (its
  largest value on intact calibration episodes): a CUSUM of the squared normalised
  residuals and, unless off, their running quantile (:func:`persistence`).

  One pair per sensor component rather than one of their mean: a single broken joint
  moves a few components a lot, which a mean over all of them would dilute.
  """
  g = component_cusums(r, cal.scale, cal.use, cal.drift) / cal.reach[cal.use][:, None]
  if cal.persist_steps:
    p = persistence(r, cal.scale, cal.use, cal.persist_steps, cal.persist_quantile)
    g = np.maximum(g, p / cal.persist_reach[cal.use][:, None])
  return np.max(g, axis=-2)


def component_cusums(r: np.ndarray, scale: np.ndarray, use: np.ndarray, drift: float) -> np.ndarray:
  """(..., C, L) one CUSUM per used component of the squared normalised residuals (..., L, C)."""
  z = r[..., use] / scale[use]
  return cusum(np.moveaxis(z * z, -1, -2), drift)


def persistence(r: np.ndarray, scale: np.ndarray, use: np.ndarray, steps: int, quantile: float) -> np.ndarray:
  """(..., C, L) per used component, the ``quantile`` of its squared normalised residual
  over the last ``steps`` control steps (0 until that many have passed)."""
  z = r[..., use] / scale[use]
  z2 = np.moveaxis(z * z, -1, -2)  # (..., C, L)
  out = np.zeros_like(z2)
  if z2.shape[-1] >= steps:
    windows = np.lib.stride_tricks.sliding_window_view(z2, steps, axis=-1)  # (..., C, L - steps + 1, steps)
    for c in range(z2.shape[-2]):  # one component at a time: the windows are steps x the residuals
      out[..., c, steps - 1:] = np.quantile(windows[..., c, :, :], quantile, axis=-1)
  return out


def calibrate(r_intact: np.ndarray, robot: Robot, sensors: str, cfg: DiagnosisConfig,
              encoder_noise_rad: float, control_dt: float) -> Calibration:
  """Scales and alarm levels from intact-hypothesis residuals (E, L, C) of intact
  episodes whose encoders had noise ``encoder_noise_rad`` (the sensor's specification)."""
  flat = r_intact.reshape(-1, r_intact.shape[-1])
  scale = np.maximum(np.sqrt(np.mean(flat * flat, 0)), SCALE_FLOOR)
  use = components(robot, sensors)
  steps = int(round(cfg.persist_s / control_dt))
  reach, persist_reach = np.ones_like(scale), np.ones_like(scale)
  reach[use] = np.maximum(component_cusums(r_intact, scale, use, cfg.drift).max(axis=(0, 2)), SCALE_FLOOR)
  if steps:
    p = persistence(r_intact, scale, use, steps, cfg.persist_quantile)
    persist_reach[use] = np.maximum(p.max(axis=(0, 2)), SCALE_FLOOR)
  return Calibration(scale=scale, threshold=float(cfg.margin), use=use, reach=reach, persist_reach=persist_reach,
                     drift=cfg.drift, persist_steps=steps, persist_quantile=cfg.persist_quantile,
                     lock_scale=math.hypot(encoder_noise_rad, cfg.lock_slack_rad))


def first_alarm(g: np.ndarray, threshold: float) -> np.ndarray:
  """(...,) index of the first step above ``threshold``, -1 for none."""
  above = g > threshold
  return np.where(above.any(-1), np.argmax(above, -1), -1)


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


def window_steps(cfg: DiagnosisConfig, control_dt: float) -> int:
  return max(1, int(math.ceil(cfg.window_s / control_dt)))
