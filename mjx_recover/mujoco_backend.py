"""The C MuJoCo backend: the same closed-loop episode with ``mujoco.mj_step`` and NumPy.

It follows :func:`mjx_recover.rollout.rollout` step for step (same controller code
through ``xp=np``, same sampling, same damage fields) and returns the same
:class:`~mjx_recover.rollout.Trajectory`, as NumPy arrays. It is the reference the MJX
rollout is validated against and, over a process pool, the peer that the benchmark
compares with (the paper's fork-join cluster, done today). Host-side and sequential.
"""

from __future__ import annotations

from typing import Optional

import mujoco
import numpy as np

from mjx_recover import controller as ctl
from mjx_recover.rollout import EpisodeConfig, Layout, Trajectory, lowest_point


def rollout(model: mujoco.MjModel, genome: np.ndarray, *, layout: Layout,
            controller: ctl.ControllerConfig, episode: EpisodeConfig,
            touch_mask: Optional[np.ndarray] = None, record_touch: bool = False,
            data: Optional[mujoco.MjData] = None) -> Trajectory:
  """Runs one closed-loop episode in C MuJoCo.

  Args:
    model: the (possibly damaged, see ``damage.damaged_mj_model``) C model.
    genome: (G,) controller weights.
    layout, controller, episode: as for the MJX rollout.
    touch_mask: (F,) 0.0 for a foot whose sensor reads "no touch".
    record_touch: also return the touch state of every control step.
    data: scratch MjData to reuse (reset here); a new one if None.

  Returns:
    The trajectory, NumPy arrays, float64.
  """
  d = data if data is not None else mujoco.MjData(model)
  mujoco.mj_resetData(model, d)
  mujoco.mj_forward(model, d)
  steps = episode.control_steps(model.opt.timestep)
  per_sample = steps // episode.samples
  actuators = np.array(layout.actuators)
  touch_adr = np.array(layout.touch_adr)
  root_xy = np.array(layout.root_xy)
  ctrl_range = model.actuator_ctrlrange[actuators]
  mask = np.ones(len(touch_adr)) if touch_mask is None else np.asarray(touch_mask, np.float64)
  genome = np.asarray(genome, np.float64)

  def low_now():
    return lowest_point(d.geom_xpos, d.geom_xmat, model.geom_size, model.geom_rbound, layout, xp=np)

  start = d.qpos[root_xy].copy()
  low = low_now()
  xy = np.empty((episode.samples, 2))
  touches = np.empty((steps, len(touch_adr)), bool) if record_touch else None
  for k in range(steps):
    touch = ctl.encode_touch(d.sensordata[touch_adr] * mask, controller, xp=np)
    if record_touch:
      touches[k] = touch > 0
    out = ctl.network(genome, touch, d.time, controller, xp=np)
    d.ctrl[actuators] = ctl.targets(out, ctrl_range)
    for _ in range(episode.control_substeps):
      mujoco.mj_step(model, d)
    low = min(low, low_now())
    if (k + 1) % per_sample == 0:
      xy[(k + 1) // per_sample - 1] = d.qpos[root_xy]
  # C MuJoCo resets the state when it meets a bad acceleration; count that as diverged.
  reset = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0
  finite = bool(np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all() and not reset)
  return Trajectory(xy=xy, start_xy=start, touch=touches, min_height=np.float64(low),
                    finite=np.bool_(finite))
