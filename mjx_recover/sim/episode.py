"""What an episode is and what it returns, without JAX: the settings (:class:`EpisodeConfig`),
the robot's static indices (:class:`Layout`), the result (:class:`Trajectory`) and the two
geometric readings both engines take of the state (torso up axis, lowest point).

Both engines use these: the MJX episode (:mod:`mjx_recover.sim.rollout`, with ``xp=jnp``)
and the C MuJoCo one (:mod:`mjx_recover.sim.mujoco_backend`), whose pool workers import
only this, the controller, the robot, MuJoCo and NumPy.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, NamedTuple, Optional

import mujoco
import numpy as np

if TYPE_CHECKING:
  from jax import Array

  from mjx_recover.sim.robot import Robot
else:
  Array = np.ndarray


class EpisodeError(ValueError):
  """Episode settings that cannot be simulated; the message says why."""


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
  """Episode length and rates.

  Attributes:
    seconds: simulated duration (default 10 s).
    control_substeps: physics steps per control step (with the MJCF's 10 ms timestep,
      2 gives a 50 Hz controller).
    samples: torso positions recorded per episode (the paper's 100).
  """

  seconds: float = 10.0
  control_substeps: int = 2
  samples: int = 100

  def control_dt(self, timestep: float) -> float:
    return timestep * self.control_substeps

  def control_steps(self, timestep: float) -> int:
    """Number of control steps; raises EpisodeError unless they fill the samples evenly."""
    if self.control_substeps < 1:
      raise EpisodeError(f"control_substeps must be >= 1, got {self.control_substeps}")
    if self.samples < 1:
      raise EpisodeError(f"samples must be >= 1, got {self.samples}")
    dt = self.control_dt(timestep)
    steps = round(self.seconds / dt)
    if not math.isclose(steps * dt, self.seconds, rel_tol=1e-6) or steps < self.samples:
      raise EpisodeError(
          f"an episode of {self.seconds} s at a {dt * 1000:g} ms control step gives "
          f"{self.seconds / dt:g} control steps; it needs a whole number of at least "
          f"{self.samples} (one per sample)")
    if steps % self.samples:
      unit = self.samples * dt
      raise EpisodeError(
          f"an episode of {self.seconds} s has {steps} control steps, which do not split into "
          f"{self.samples} equal sample intervals; use a multiple of {unit:g} s")
    return steps

  def physics_steps(self, timestep: float) -> int:
    return self.control_steps(timestep) * self.control_substeps



@dataclasses.dataclass(frozen=True)
class Layout:
  """Static index arrays the jitted episode gathers with (hashable, so jit-static)."""

  root_xy: tuple[int, ...]
  root_quat: tuple[int, ...]
  actuators: tuple[int, ...]
  touch_adr: tuple[int, ...]
  collision_geoms: tuple[int, ...]
  collision_types: tuple[int, ...]

  @classmethod
  def of(cls, robot: Robot) -> Layout:
    return cls(
        root_xy=tuple(int(i) for i in robot.root_qpos[:2]),
        root_quat=tuple(int(i) for i in robot.root_qpos[3:7]),
        actuators=tuple(int(i) for i in robot.actuator_ids),
        touch_adr=tuple(int(i) for i in robot.touch_adr),
        collision_geoms=tuple(int(i) for i in robot.collision_geoms),
        collision_types=tuple(int(robot.mj_model.geom_type[g]) for g in robot.collision_geoms),
    )



class Trajectory(NamedTuple):
  """What one episode returns; leading batch axes are added by vmap.

  Attributes:
    xy: (samples, 2) torso (x, y) at the end of each sample interval.
    start_xy: (2,) torso (x, y) at the start.
    touch: (control_steps, feet) bool, foot down at each control step; None unless
      recorded.
    min_height: scalar, lowest point of any collision geom over the episode (m);
      clearly negative means a body part sank through the floor.
    finite: scalar bool, the state stayed finite to the end.
    up: (samples,) world z of the torso's up axis at the samples' instants (1 upright,
      0 on its side, -1 upside down).
  """

  xy: Array
  start_xy: Array
  touch: Optional[Array]
  min_height: Array
  finite: Array
  up: Array

  @property
  def displacement(self) -> Array:
    """(2,) final minus initial torso (x, y)."""
    return self.xy[..., -1, :] - self.start_xy

  @property
  def upright_distance_x(self) -> Array:
    """Distance along +X until the first sample with the torso upside down (its x there
    minus the start's); the whole displacement if it never turns over. NumPy or JAX
    arrays alike."""
    flipped = self.up < 0
    first = flipped & (flipped.cumsum(axis=-1) == 1)  # one-hot at the first upside-down sample
    x = self.xy[..., 0] - self.start_xy[..., None, 0]
    return (x * first).sum(axis=-1) + (1 - first.sum(axis=-1)) * self.displacement[..., 0]

  @property
  def upright_fraction(self) -> Array:
    """Fraction of the samples with the torso's up axis above the horizontal."""
    return (self.up > 0).mean(axis=-1)

  @property
  def upside_down(self) -> Array:
    """Whether the episode ended with the torso's up axis below the horizontal."""
    return self.up[..., -1] < 0

  @property
  def relative_xy(self) -> Array:
    """(samples, 2) torso (x, y) relative to the start (how baselines are compared)."""
    return self.xy - self.start_xy[..., None, :]


# What turning over costs the upright distance (m): more than any gait of these robots
# travels in an episode, so a genome that turns over ranks below every one that does not.
TURNED_OVER_M = 100.0


def distance_x(traj: Trajectory, upright: bool = False) -> Array:
  """Distance along +X of ``traj`` (batch axes kept): the whole displacement, or
  (``upright``) the way until the torso first turns upside down, less
  :data:`TURNED_OVER_M` if it does. NumPy or JAX arrays alike."""
  if not upright:
    return traj.displacement[..., 0]
  return traj.upright_distance_x - TURNED_OVER_M * (traj.up < 0).any(axis=-1)


def up_axis_z(quat):
  """World z of a body's up (local z) axis from its (w, x, y, z) orientation quaternion."""
  return 1 - 2 * (quat[..., 1] ** 2 + quat[..., 2] ** 2)


def lowest_point(geom_xpos, geom_xmat, geom_size, geom_rbound, layout: Layout, xp=np):
  """Lowest world z over the collision geoms: exact for spheres, capsules and boxes.

  Works on MJX arrays (``xp=jnp``) and on C MuJoCo's (``xp=np``); ``geom_xmat`` is
  (ngeom, 3, 3) or (ngeom, 9).
  """
  g = np.array(layout.collision_geoms)
  types = np.array(layout.collision_types)
  z = geom_xpos[g, 2]
  zrow = geom_xmat.reshape(-1, 3, 3)[g, 2, :]  # world-z row of each geom frame
  size = geom_size[g]
  sphere = z - size[:, 0]
  capsule = z - xp.abs(zrow[:, 2]) * size[:, 1] - size[:, 0]
  box = z - xp.sum(xp.abs(zrow) * size, axis=-1)
  other = z - geom_rbound[g]
  low = xp.where(types == int(mujoco.mjtGeom.mjGEOM_SPHERE), sphere,
                 xp.where(types == int(mujoco.mjtGeom.mjGEOM_CAPSULE), capsule,
                          xp.where(types == int(mujoco.mjtGeom.mjGEOM_BOX), box, other)))
  return xp.min(low)
