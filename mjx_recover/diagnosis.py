"""Fault detection by residuals against the self-model, and diagnosis by a bank of hypotheses.

The self-model (batched MJX) follows the plant (:mod:`mjx_recover.plant`) through its
observations. Every ``resync_every`` control steps it is re-synchronised to the
observed state: the torso pose from motion capture and the IMU, the torso's angular
velocity from the gyro, and (with every sensor) the joint angles from the encoders;
what is not observed (the torso's linear velocity, the joint velocities, and with the
torso-only sensor set the joint angles) it carries over from its own prediction, as
an observer does. Between re-synchronisations it predicts every observation from the
motor targets the robot really sent. The default re-synchronises every 5 control steps
(0.1 s): over one 20 ms step the torso of a robot that has lost a segment moves about
as far from the intact prediction as the motion-capture noise, over 0.1 s several
times that, while the reflex gait's chaos has no time to grow (each window starts from
the observed state again).

A residual is observation minus prediction, per sensor component (a quaternion's as a
rotation vector), divided by that component's residual spread on intact noisy runs
(the sensor noise carried through the re-synchronisation plus what remains of the
self-model's error), so that its square is 1 on average for the intact robot.
Detection accumulates each component's square with a one-sided CUSUM,
``g = max(0, g + z^2 - 1 - drift)``, and raises an alarm when the largest of them
passes a threshold calibrated on intact noisy episodes. Diagnosis runs every hypothesis (intact, each
joint lost, limp, locked at its observed angle and weak) from the alarm on, in one
batched program, and ranks them by the summed statistic over a window: the negative
log-likelihood of the observations under Gaussian residuals, up to a constant.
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

from mjx_recover import damage as dmg
from mjx_recover.plant import Channels
from mjx_recover.robot import Robot

SENSOR_SETS = ("all", "torso")  # every sensor; torso pose, IMU and touch only (no encoders)
BATCH = 64  # (hypothesis, sequence) pairs per compiled call of the self-model
SCALE_FLOOR = 1e-4  # residual spreads below this are taken as this (noise-free calibration)


@dataclasses.dataclass(frozen=True)
class DiagnosisConfig:
  """Settings of detection and diagnosis.

  Attributes:
    resync_every: control steps between re-synchronisations to the observed state.
    drift: CUSUM drift ``k``: how far above its intact mean the statistic must sit to
      accumulate.
    margin: threshold = margin x the largest detector value of the calibration episodes.
    window_s: seconds after the alarm over which the hypotheses are ranked.
    weak_factor: the motor strength of the "weak" hypotheses.
  """

  resync_every: int = 5
  drift: float = 1.0
  margin: float = 1.2
  window_s: float = 2.0
  weak_factor: float = 0.5

  def __post_init__(self):
    if not isinstance(self.resync_every, int) or self.resync_every < 1:
      raise ValueError(f"resync_every must be a whole number >= 1, got {self.resync_every!r}")
    if not (self.drift >= 0 and self.margin >= 1 and self.window_s > 0 and self.weak_factor >= 0):
      raise ValueError("drift must be >= 0, margin >= 1, window_s > 0 and weak_factor >= 0")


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
        jid = robot.mj_model.joint(robot.spec.joints[joint - 1].name).id
        lo, hi = robot.mj_model.jnt_range[jid]
        a = np.clip(angles[:, joint - 1], lo + dmg.LOCK_WIDTH, hi - dmg.LOCK_WIDTH)
        jr[:, h, jid] = np.stack([a - dmg.LOCK_WIDTH, a + dmg.LOCK_WIDTH], -1)
    return fields


@dataclasses.dataclass(frozen=True)
class _Index:
  """Static indices of the robot the tracking program gathers with."""

  root_qpos: tuple[int, ...]
  root_dof: int
  joint_qpos: tuple[int, ...]
  actuators: tuple[int, ...]
  touch_adr: tuple[int, ...]
  channels: Channels
  substeps: int
  resync_every: int
  touch_threshold: float

  @classmethod
  def of(cls, robot: Robot, substeps: int, resync_every: int, touch_threshold: float) -> _Index:
    m = robot.mj_model
    root = int(np.flatnonzero(m.jnt_qposadr == robot.root_qpos[0])[0])
    return cls(tuple(int(i) for i in robot.root_qpos), int(m.jnt_dofadr[root]),
               tuple(int(i) for i in robot.joint_qpos), tuple(int(i) for i in robot.actuator_ids),
               tuple(int(i) for i in robot.touch_adr), Channels.of(robot), substeps, resync_every,
               touch_threshold)


def _track(model: mjx.Model, data0: mjx.Data, fields: dict, encoder_mask, touch_mask, qpos0, qvel0,
           ctrl, obs, sync_joints, idx: _Index) -> tuple[jax.Array, jax.Array, jax.Array]:
  """One hypothesis following one observation sequence: predictions (L, D), and the
  self-model's qpos (L, nq) and qvel (L, nv) after each control step."""
  m = dmg.apply(model, fields)
  ch = idx.channels
  root, joints, act = np.array(idx.root_qpos), np.array(idx.joint_qpos), np.array(idx.actuators)
  gyro = np.arange(idx.root_dof + 3, idx.root_dof + 6)

  def sync(d, o):
    quat = o[ch.quaternion] / jnp.linalg.norm(o[ch.quaternion])
    qpos = d.qpos.at[root].set(jnp.concatenate([o[ch.position], quat]))
    qpos = qpos.at[joints].set(jnp.where(sync_joints, o[ch.encoders], qpos[joints]))
    return d.replace(qpos=qpos, qvel=d.qvel.at[gyro].set(o[ch.gyro]))

  def step(carry, x):
    d, k = carry
    u, o = x
    d = jax.lax.cond(k % idx.resync_every == 0, sync, lambda d, o: d, d, o)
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
    batched = jax.vmap(functools.partial(_track, idx=self.idx), in_axes=(None, None, 0, 0, 0, 0, 0, 0, 0, 0))
    self._run = jax.jit(batched)

  def __call__(self, fields: dict, encoder_mask, touch_mask, qpos0, qvel0, ctrl, obs, sync_joints):
    """Predictions (N, L, D), qpos (N, L, nq), qvel (N, L, nv) for N pairs; every
    argument has a leading N axis.

    ``obs`` (N, L + 1, D) are the observations from the window's start; ``ctrl``
    (N, L, nu) the motor targets sent; ``sync_joints`` (N,) whether the encoders
    re-synchronise the joints (the "all" sensor set).
    """
    args = (fields, encoder_mask, touch_mask, qpos0, qvel0, ctrl, obs, sync_joints)
    n = len(sync_joints)
    outs = []
    for start in range(0, n, self.batch):  # one compiled shape: chunks, the last one padded
      idx = np.minimum(np.arange(start, start + self.batch), n - 1)
      *floats, sync = jax.tree.map(lambda a: np.asarray(a)[idx], args)
      floats = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), floats)
      out = self._run(self.model, self.data0, *floats, jnp.asarray(sync, bool))
      outs.append(jax.tree.map(lambda a: np.asarray(a)[:n - start], out))
    return tuple(np.concatenate(x) for x in zip(*outs))


def track_intact(tracker: Tracker, bank: Bank, obs: np.ndarray, ctrl: np.ndarray) -> dict:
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
                 np.concatenate([ctrl, ctrl]), np.concatenate([obs, obs]), np.repeat([True, False], n))
  return {sensors: tuple(a[i * n:(i + 1) * n] for a in both) for i, sensors in enumerate(SENSOR_SETS)}


def score_bank(tracker: Tracker, bank: Bank, obs: np.ndarray, ctrl: np.ndarray, jobs: list, tracked: dict,
               window: int) -> tuple[np.ndarray, np.ndarray]:
  """Every hypothesis over ``window`` control steps of each job, in one batched program.

  Args:
    jobs: (sequence index, sensor set, window start, Calibration) each; the hypotheses
      start from the intact self-model's state (``tracked``, from :func:`track_intact`)
      there, and the calibration's scales normalise their residuals.

  Returns:
    Scores (B, H), the summed statistic (lower is likelier), and the joint angles (B, J)
    rad that the locked hypotheses were locked at (encoders, or with the torso-only
    set the self-model's estimate).
  """
  robot, h = tracker.robot, len(bank.names)
  ch = Channels.of(robot)
  if not jobs:
    return np.zeros((0, h)), np.zeros((0, robot.num_joints))
  qs = np.stack([tracked[s][1][i, t0 - 1] for i, s, t0, _ in jobs])
  vs = np.stack([tracked[s][2][i, t0 - 1] for i, s, t0, _ in jobs])
  angles = np.stack([obs[i, t0, ch.encoders] if s == "all" else q[robot.joint_qpos]
                     for (i, s, t0, _), q in zip(jobs, qs)])
  fields = {k: v.reshape((-1,) + v.shape[2:]) for k, v in bank.locked_at(robot, angles).items()}
  # A locked hypothesis starts with its joint still (the intact self-model's estimate of
  # that joint's velocity would throw it against its own lock).
  vh = np.repeat(vs[:, None], h, axis=1)
  for k, joint in enumerate(bank.locked_joint):
    if joint:
      vh[:, k, robot.joint_dof[joint - 1]] = 0.0
  rep = functools.partial(np.repeat, repeats=h, axis=0)
  wobs = np.stack([obs[i, t0:t0 + window + 1] for i, _, t0, _ in jobs])
  wctrl = np.stack([ctrl[i, t0:t0 + window] for i, _, t0, _ in jobs])
  b = len(jobs)
  pred = tracker(fields, np.tile(bank.encoder_mask, (b, 1)), np.tile(bank.touch_mask, (b, 1)), rep(qs),
                 vh.reshape(b * h, -1), rep(wctrl), rep(wobs), rep(np.array([s == "all" for _, s, _, _ in jobs])))[0]
  r = residuals(rep(wobs), pred, ch).reshape(b, h, window, -1)
  scores = np.stack([statistic(r[k], c.scale, c.use).sum(-1) for k, (*_, c) in enumerate(jobs)])
  return scores, angles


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


def statistic(r: np.ndarray, scale: np.ndarray, use: np.ndarray) -> np.ndarray:
  """Per-step statistic (..., L): the mean squared normalised residual of ``use``
  (summed over a window, the negative log-likelihood that ranks hypotheses)."""
  z = r[..., use] / scale[use]
  return np.mean(z * z, -1)


def cusum(s: np.ndarray, drift: float) -> np.ndarray:
  """One-sided CUSUM (..., L) of statistics whose intact mean is 1."""
  g = np.zeros(s.shape[:-1])
  out = np.empty_like(s)
  for t in range(s.shape[-1]):
    g = np.maximum(0.0, g + s[..., t] - 1.0 - drift)
    out[..., t] = g
  return out


class Calibration(NamedTuple):
  """What intact noisy episodes set, for one sensor set."""

  scale: np.ndarray  # (components,) residual spread
  threshold: float  # CUSUM alarm threshold
  use: np.ndarray  # the residual components of this sensor set


def detector(r: np.ndarray, scale: np.ndarray, use: np.ndarray, drift: float) -> np.ndarray:
  """(..., L) the largest of the per-component CUSUMs of squared normalised residuals.

  One CUSUM per sensor component rather than one of their mean: a single broken joint
  moves a few components a lot, which a mean over all of them would dilute.
  """
  z = r[..., use] / scale[use]
  return np.max(cusum(np.moveaxis(z * z, -1, -2), drift), axis=-2)


def calibrate(r_intact: np.ndarray, robot: Robot, sensors: str, cfg: DiagnosisConfig) -> Calibration:
  """Scales and threshold from intact-hypothesis residuals (E, L, C) of intact episodes."""
  flat = r_intact.reshape(-1, r_intact.shape[-1])
  scale = np.maximum(np.sqrt(np.mean(flat * flat, 0)), SCALE_FLOOR)
  use = components(robot, sensors)
  g = detector(r_intact, scale, use, cfg.drift)
  return Calibration(scale, float(cfg.margin * np.max(g)), use)


def first_alarm(g: np.ndarray, threshold: float) -> np.ndarray:
  """(...,) index of the first step above ``threshold``, -1 for none."""
  above = g > threshold
  return np.where(above.any(-1), np.argmax(above, -1), -1)


def rank(scores: np.ndarray, names: list[str]) -> list[tuple[str, float]]:
  """Hypotheses best first: (name, summed statistic) in ascending score."""
  order = np.argsort(scores, kind="stable")
  return [(names[i], float(scores[i])) for i in order]


def window_steps(cfg: DiagnosisConfig, control_dt: float) -> int:
  return max(1, int(math.ceil(cfg.window_s / control_dt)))
