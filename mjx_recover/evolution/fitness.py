"""Fitness functions of the paper, on trajectories. All are maximised by the GA.

* Intact gait (2.2): distance travelled along +X, ``x_end - x_start``.
* Recovery (3.3): ``sum_i |ct_i - bt_i|``, the summed Euclidean distance between the
  100 sampled torso positions of the current trajectory and of the intact baseline,
  both taken relative to their start. The GA maximises its negative.
* Recovery with the optional upright term (``upright=True``; not the paper's): a sample
  at which the torso is upside down (its up axis below the horizontal) costs at least
  ``|bt_i|``, what it would cost had the robot not moved at all. A controller that flips
  the robot and slides on its back then scores no better than standing still.
* Distance with the upright term (``upright=True``; MAP-Elites' recovery for distance):
  the distance along +X until the torso first turns upside down, less 100 m if it does
  (:data:`mjx_recover.sim.episode.TURNED_OVER_M`): what a gait makes on its back does not
  count, and a gait that turns over ranks below every one that stays upright.

A trajectory whose state went non-finite scores NaN here; the GA maps that to -inf.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjx_recover.sim import episode
from mjx_recover.sim.rollout import Trajectory

KINDS = ("distance_x", "recovery")


def distance_x(traj: Trajectory, upright: bool = False) -> jax.Array:
  """Distance along +X (``upright``: until the torso first turns upside down, less
  :data:`mjx_recover.sim.episode.TURNED_OVER_M` if it does); batch axes of ``traj`` are kept."""
  return jnp.where(traj.finite, episode.distance_x(traj, upright), jnp.nan)


def trajectory_error(traj: Trajectory, baseline_xy: jax.Array, upright: bool = False) -> jax.Array:
  """The paper's summed 100-point distance to the baseline (m); lower is closer.

  Args:
    traj: trajectory with ``xy`` of shape (..., samples, 2).
    baseline_xy: (samples, 2) baseline, relative to its own start.
    upright: an upside-down sample costs at least the baseline's distance from its start.
  """
  err = jnp.linalg.norm(traj.relative_xy - baseline_xy, axis=-1)
  if upright:
    err = jnp.where(traj.up < 0, jnp.maximum(err, jnp.linalg.norm(baseline_xy, axis=-1)), err)
  return jnp.where(traj.finite, jnp.sum(err, axis=-1), jnp.nan)


def fitness(kind: str, traj: Trajectory, baseline_xy: jax.Array | None = None, upright: bool = False
            ) -> jax.Array:
  """The GA's fitness (maximised) of kind "distance_x" or "recovery" (``upright``: with
  the upright term of either)."""
  if kind == "distance_x":
    return distance_x(traj, upright)
  if kind == "recovery":
    if baseline_xy is None:
      raise ValueError("recovery fitness needs the intact baseline trajectory")
    return -trajectory_error(traj, baseline_xy, upright)
  raise ValueError(f"unknown fitness {kind!r}; known: {KINDS}")
