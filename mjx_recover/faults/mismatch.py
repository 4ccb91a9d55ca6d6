"""The plant's model error: a real robot is not its self-model.

A :class:`Mismatch` is one robot's fixed parameter errors, drawn once from a seed at a
stated scale ``s`` (``--plant-mismatch``; 0.1 is "10 %"), each error uniform in its range:

==========================  ====================  ==========================
what                        how                   range at scale ``s``
==========================  ====================  ==========================
friction (every geom)       one factor            x (1 +- s)
each body's mass, inertia   a factor per body     x (1 +- s / 2)
each actuator's gain (kp)   a factor per motor    x (1 +- s / 2)
each joint's damping        a factor per joint    x (1 +- s)
each encoder                a fixed bias          +- s x ENCODER_BIAS_RAD
==========================  ====================  ==========================

The plant applies it to every C model it runs (the intact robot and every broken one,
by names, so an amputated model keeps the errors of the bodies it still has); the
self-model never sees it. Host-side, NumPy.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import mujoco
import numpy as np

from mjx_recover.sim.robot import Robot

ENCODER_BIAS_RAD = math.radians(2.0)  # an encoder's bias at scale 1 (0.2 deg at 10 %)
SEED_STREAM = 0x6D69  # the mismatch's own random stream of the run's seed
MODEL_STREAM = 0x5E1F  # within it, the self-model's drawn errors (Config.model_spread), never the plant's


class Mismatch(NamedTuple):
  """One robot's parameter errors (factors multiply the self-model's value)."""

  scale: float
  friction: float
  mass: dict  # body name -> factor
  gain: dict  # actuator name -> factor
  damping: dict  # joint name -> factor
  encoder_bias: np.ndarray  # (joints,) rad, added to every encoder reading

  def to_dict(self) -> dict:
    return {"scale": self.scale, "friction": self.friction, "mass": self.mass, "gain": self.gain,
            "damping": self.damping, "encoder_bias_rad": self.encoder_bias.tolist()}

  def apply(self, model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``model`` with these errors; bodies, motors and joints it lacks are skipped."""
    m = model.__copy__()
    m.geom_friction[:, 0] *= self.friction
    for kind, table, apply in ((mujoco.mjtObj.mjOBJ_BODY, self.mass, _scale_body),
                               (mujoco.mjtObj.mjOBJ_ACTUATOR, self.gain, _scale_gain),
                               (mujoco.mjtObj.mjOBJ_JOINT, self.damping, _scale_damping)):
      for name, factor in table.items():
        i = mujoco.mj_name2id(m, kind, name)
        if i >= 0:
          apply(m, i, factor)
    d = mujoco.MjData(m)
    mujoco.mj_setConst(m, d)  # the mass-derived constants (body_invweight0, ...)
    return m


def _scale_body(m, i, f):
  m.body_mass[i] *= f
  m.body_inertia[i] *= f


def _scale_gain(m, i, f):
  m.actuator_gainprm[i, 0] *= f  # a position servo: force = kp (ctrl - q)
  m.actuator_biasprm[i, 1] *= f


def _scale_damping(m, i, f):
  m.dof_damping[m.jnt_dofadr[i]] *= f


def draw(robot: Robot, scale: float, seed: int, index: tuple = ()) -> Optional[Mismatch]:
  """The robot's errors at ``scale`` from ``seed`` (None at scale 0: the plant is the model).
  ``index`` (ints), if given, draws the self-model's errors of that index instead
  (``MODEL_STREAM``): other numbers than the plant's of the same seed."""
  if not scale:
    return None
  if not 0 < scale < 1:
    raise ValueError(f"plant mismatch must be a fraction in [0, 1), got {scale}")
  rng = np.random.default_rng([seed, SEED_STREAM] + ([MODEL_STREAM, *index] if index else []))
  m = robot.mj_model
  u = lambda n: rng.uniform(-1.0, 1.0, n)  # noqa: E731
  bodies = [m.body(i).name for i in range(1, m.nbody) if m.body_mass[i] > 0]
  motors = [j.actuator for j in robot.spec.joints]
  joints = [j.name for j in robot.spec.joints]
  return Mismatch(scale=float(scale), friction=float(1 + scale * u(1)[0]),
                  mass=dict(zip(bodies, (1 + scale / 2 * u(len(bodies))).tolist())),
                  gain=dict(zip(motors, (1 + scale / 2 * u(len(motors))).tolist())),
                  damping=dict(zip(joints, (1 + scale * u(len(joints))).tolist())),
                  encoder_bias=scale * ENCODER_BIAS_RAD * u(len(joints)))
