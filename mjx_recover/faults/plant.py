"""The plant: the robot that really breaks, in C MuJoCo, seen only through its sensors.

The plant is not the self-model. It is C MuJoCo (float64) running a genuinely damaged
model from the fault on: a lost segment is deleted with ``mujoco.MjSpec`` (subtree,
actuators and foot sensor, :func:`mjx_recover.damage.amputated_model`); a limp, locked
or weak joint is applied to the model's fields. A locked joint seizes at the angle it
has when the fault strikes. The episode starts from a randomised pose (every hinge and
the torso yaw perturbed) and the fault strikes at ``fault_time``.

The robot is observed only through what a real robot of this kind has, each reading
with its own noise (:class:`SensorNoise`), once per control step:

* joint encoders (one angle per joint, rad). The encoder of a joint whose segment is
  gone, and of every joint below it, reads 0 rad plus its noise: the wire is cut.
* an IMU on the torso: orientation (a unit quaternion, perturbed by a random rotation
  of ``orientation_rad`` per axis) and angular velocity in the torso frame (rad/s).
* the torso position (x, y, z) from odometry or motion capture (m).
* the foot touch sensors (binary; a lost foot reads "no touch"), each reading flipped
  with probability ``touch_flip``.

The controller runs on the observed touch, as it would on the real robot; the motor
targets it sends are known exactly. Host-side, NumPy, sequential.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import mujoco
import numpy as np

from mjx_recover.config.parts import SensorNoise
from mjx_recover.faults.mismatch import Mismatch
from mjx_recover.sim import controller as ctl
from mjx_recover.sim import damage as dmg
from mjx_recover.sim.robot import Robot
from mjx_recover.sim.rollout import EpisodeConfig


NOISE_FREE = SensorNoise(0.0, 0.0, 0.0, 0.0, 0.0)


class Channels(NamedTuple):
  """Slices of an observation vector: encoders, position, quaternion, gyro, touch."""

  encoders: slice
  position: slice
  quaternion: slice
  gyro: slice
  touch: slice

  @classmethod
  def of(cls, robot: Robot) -> Channels:
    j, f = robot.num_joints, robot.num_feet
    return cls(slice(0, j), slice(j, j + 3), slice(j + 3, j + 7), slice(j + 7, j + 10),
               slice(j + 10, j + 10 + f))


class PlantLog(NamedTuple):
  """One plant episode as the robot saw it.

  Attributes:
    obs: (T + 1, D) observations before each control step and after the last.
    ctrl: (T, nu) motor targets sent at each control step (the intact robot's actuators).
    fault_step: control step at whose start the fault struck (T + 1: never).
    true_qpos: (T + 1, nq_intact) the plant's true pose in the intact layout (lost
      joints 0), for validation only.
  """

  obs: np.ndarray
  ctrl: np.ndarray
  fault_step: int
  true_qpos: np.ndarray


class _Body:
  """A C model of the plant and where each intact-robot quantity lives in it."""

  def __init__(self, robot: Robot, model: mujoco.MjModel):
    self.m = model
    self.d = mujoco.MjData(model)
    self.names = [model.joint(i).name for i in range(model.njnt)]
    intact = robot.mj_model
    self.joint_qpos = np.array([model.joint(j.name).qposadr[0] if j.name in self.names else -1
                                for j in robot.spec.joints])
    self.actuators = np.array([_find(model, mujoco.mjtObj.mjOBJ_ACTUATOR, j.actuator)
                               for j in robot.spec.joints])
    sensors = [_find(model, mujoco.mjtObj.mjOBJ_SENSOR, f.sensor) for f in robot.spec.feet]
    self.touch_adr = np.array([model.sensor_adr[s] if s >= 0 else -1 for s in sensors])
    root = intact.joint(int(np.flatnonzero(intact.jnt_qposadr == robot.root_qpos[0])[0])).name
    self.root_qpos = model.joint(root).qposadr[0]
    self.root_dof = model.joint(root).dofadr[0]

  def copy_state_from(self, other: _Body):
    """Takes the state of ``other`` (joints matched by name), then recomputes."""
    for i, name in enumerate(self.names):
      if name in other.names:
        j = other.names.index(name)
        n = {0: 7, 1: 4, 2: 1, 3: 1}[int(self.m.jnt_type[i])]
        v = {0: 6, 1: 3, 2: 1, 3: 1}[int(self.m.jnt_type[i])]
        qa, oa = self.m.jnt_qposadr[i], other.m.jnt_qposadr[j]
        da, ob = self.m.jnt_dofadr[i], other.m.jnt_dofadr[j]
        self.d.qpos[qa:qa + n] = other.d.qpos[oa:oa + n]
        self.d.qvel[da:da + v] = other.d.qvel[ob:ob + v]
    self.d.time = other.d.time
    mujoco.mj_forward(self.m, self.d)

  def touch(self, threshold: float) -> np.ndarray:
    ok = self.touch_adr >= 0
    out = np.zeros(len(self.touch_adr))
    out[ok] = self.d.sensordata[self.touch_adr[ok]] > threshold
    return out

  def encoders(self) -> np.ndarray:
    ok = self.joint_qpos >= 0
    out = np.zeros(len(self.joint_qpos))
    out[ok] = self.d.qpos[self.joint_qpos[ok]]
    return out


def _find(model, kind, name) -> int:
  return mujoco.mj_name2id(model, kind, name)


def faulty_model(robot: Robot, fault: dmg.Fault, angle_now: float) -> mujoco.MjModel:
  """The plant's C model after ``fault``; a locked joint seizes at ``angle_now`` (rad),
  or at its fault's own angle (degrees) when it has one."""
  if fault.kind == "lost":
    return dmg.amputated_model(robot, dmg.Damage((fault,)))
  if fault.kind == "locked":
    angle = float(dmg.seizable(robot, fault.joint, angle_now if fault.value is None else math.radians(fault.value)))
    fault = dmg.Fault("locked", fault.joint, math.degrees(angle))
  return dmg.damaged_mj_model(robot, dmg.Damage((fault,)))


def observe(robot: Robot, body: _Body, noise: SensorNoise, controller: ctl.ControllerConfig,
            rng: np.random.Generator, encoder_bias: np.ndarray | float = 0.0) -> np.ndarray:
  """One noisy observation (D,) of the plant's current state (``encoder_bias``: (joints,)
  rad added to the encoders still attached, a mismatched robot's calibration error)."""
  d = body.d
  bias = np.where(body.joint_qpos >= 0, encoder_bias, 0.0)
  enc = body.encoders() + bias + rng.normal(0, noise.encoder_rad, robot.num_joints)
  pos = d.qpos[body.root_qpos:body.root_qpos + 3] + rng.normal(0, noise.position_m, 3)
  quat = np.empty(4)
  mujoco.mju_mulQuat(quat, d.qpos[body.root_qpos + 3:body.root_qpos + 7],
                     _small_rotation(rng.normal(0, noise.orientation_rad, 3)))
  gyro = d.qvel[body.root_dof + 3:body.root_dof + 6] + rng.normal(0, noise.gyro_rad_s, 3)
  touch = body.touch(controller.touch_threshold)
  flips = rng.random(robot.num_feet) < noise.touch_flip
  touch = np.where(flips, 1.0 - touch, touch)
  return np.concatenate([enc, pos, quat, gyro, touch])


def _small_rotation(rotvec: np.ndarray) -> np.ndarray:
  quat = np.array([1.0, 0.0, 0.0, 0.0])
  angle = float(np.linalg.norm(rotvec))
  if angle > 0:
    mujoco.mju_axisAngle2Quat(quat, rotvec / angle, angle)
  return quat


def run(robot: Robot, genome: np.ndarray, controller: ctl.ControllerConfig, episode: EpisodeConfig,
        fault: dmg.Fault | None, fault_time: float, noise: SensorNoise, rng: np.random.Generator,
        start_qpos: np.ndarray | None = None, mismatch: Mismatch | None = None) -> PlantLog:
  """One closed-loop episode on the plant; the fault (if any) strikes at ``fault_time``.

  Args:
    genome: the controller running on the robot.
    episode: its length and control rate.
    fault: one fault, or None for an intact episode.
    noise: the sensors' noise.
    rng: draws the sensor noise.
    start_qpos: (nq,) initial pose of the intact model (default its qpos0).
    mismatch: the robot's errors against the self-model (None: the plant is the model),
      applied to the intact and the broken model alike.
  """
  steps = episode.control_steps(robot.timestep)
  dt = episode.control_dt(robot.timestep)
  fault_step = steps + 1 if fault is None else int(round(fault_time / dt))
  own = (lambda model: model) if mismatch is None else mismatch.apply
  body = _Body(robot, own(robot.mj_model))
  bias = 0.0 if mismatch is None else mismatch.encoder_bias
  if start_qpos is not None:
    body.d.qpos[:] = start_qpos
  mujoco.mj_forward(body.m, body.d)
  ctrl_range = robot.mj_model.actuator_ctrlrange[robot.actuator_ids]
  genome = np.asarray(genome, np.float64)
  obs, ctrls, true_qpos = [], [], []

  def true_pose():
    q = np.array(robot.mj_model.qpos0)
    q[robot.root_qpos] = body.d.qpos[body.root_qpos:body.root_qpos + 7]
    q[robot.joint_qpos] = body.encoders()
    return q

  for k in range(steps + 1):
    if k == fault_step:
      angle = body.d.qpos[body.joint_qpos[fault.joint - 1]]
      broken = _Body(robot, own(faulty_model(robot, fault, angle)))
      broken.copy_state_from(body)
      body = broken
    o = observe(robot, body, noise, controller, rng, bias)
    obs.append(o)
    true_qpos.append(true_pose())
    if k == steps:
      break
    touch = ctl.encode_touch(o[Channels.of(robot).touch], controller, xp=np)  # 0/1 as a force in N
    ctrl = ctl.targets(ctl.network(genome, touch, body.d.time, controller, xp=np), ctrl_range)
    ctrls.append(ctrl)
    alive = body.actuators >= 0
    body.d.ctrl[body.actuators[alive]] = ctrl[alive]
    for _ in range(episode.control_substeps):
      mujoco.mj_step(body.m, body.d)
  return PlantLog(obs=np.array(obs), ctrl=np.array(ctrls), fault_step=fault_step,
                  true_qpos=np.array(true_qpos))
