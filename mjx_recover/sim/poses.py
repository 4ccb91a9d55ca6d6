"""Start poses: the model's own, and slightly perturbed ones."""

from __future__ import annotations

import math

import numpy as np

from mjx_recover.sim.robot import Robot


def perturbed_pose(robot: Robot, rng: np.random.Generator, joint_deg: float, yaw_deg: float) -> np.ndarray:
  """(nq,) the model's initial pose with every hinge offset by up to ``joint_deg`` and the
  torso yawed by up to ``yaw_deg`` (uniform; draws the hinges first, then the yaw)."""
  q = np.array(robot.mj_model.qpos0, copy=True)
  q[robot.joint_qpos] += np.radians(rng.uniform(-joint_deg, joint_deg, robot.num_joints))
  yaw = math.radians(rng.uniform(-yaw_deg, yaw_deg))
  w, x, y, z = q[robot.root_qpos[3:7]]
  c, s = math.cos(yaw / 2), math.sin(yaw / 2)  # (c, 0, 0, s) * (w, x, y, z)
  q[robot.root_qpos[3:7]] = (c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w)
  return q


def perturbed_poses(robot: Robot, count: int, degrees: float, seed) -> np.ndarray:
  """(count, nq) :func:`perturbed_pose` ``count`` times, hinges and yaw within ``degrees``,
  from the random stream ``seed`` (an int or a list of ints)."""
  rng = np.random.default_rng(seed)
  return np.array([perturbed_pose(robot, rng, degrees, degrees) for _ in range(count)]).reshape(
      count, robot.mj_model.nq)
