"""The C MuJoCo backend: the same closed-loop episode with ``mujoco.mj_step`` and NumPy.

It follows :func:`mjx_recover.rollout.rollout` step for step (same controller code
through ``xp=np``, same sampling, same damage fields) and returns the same
:class:`~mjx_recover.rollout.Trajectory`, as NumPy arrays. It is the reference the MJX
rollout is validated against and, over a process pool, the peer that the benchmark
compares with (the paper's fork-join cluster, done today). Host-side and sequential.
"""

from __future__ import annotations

import atexit
import copy
import os
from typing import Callable, Optional

import mujoco
import numpy as np

from mjx_recover.sim import controller as ctl
from mjx_recover.sim.episode import EpisodeConfig, Layout, Trajectory, lowest_point, up_axis_z


def rollout(model: mujoco.MjModel, genome: np.ndarray, *, layout: Layout,
            controller: ctl.ControllerConfig, episode: EpisodeConfig,
            touch_mask: Optional[np.ndarray] = None, record_touch: bool = False,
            data: Optional[mujoco.MjData] = None,
            on_control_step: Optional[Callable[[int, mujoco.MjData], None]] = None,
            qpos: Optional[np.ndarray] = None) -> Trajectory:
  """Runs one closed-loop episode in C MuJoCo.

  Args:
    model: the (possibly damaged, see ``damage.damaged_mj_model``) C model.
    genome: (G,) controller weights.
    layout, controller, episode: as for the MJX rollout.
    touch_mask: (F,) 0.0 for a foot whose sensor reads "no touch".
    record_touch: also return the touch state of every control step.
    data: scratch MjData to reuse (reset here); a new one if None.
    on_control_step: called as ``f(k, data)`` before control step k and after the last
      (k = steps), e.g. to render frames.
    qpos: (nq,) the pose it starts from at rest (default the model's ``qpos0``; a
      scenario's is ``scenario.data0.qpos``). Not carried in ``qpos0``: a hinge's
      ``qpos0`` is its reference angle, from which its body's rotation is measured.

  Returns:
    The trajectory, NumPy arrays, float64.
  """
  d = data if data is not None else mujoco.MjData(model)
  mujoco.mj_resetData(model, d)
  if qpos is not None:
    d.qpos[:] = qpos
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
  bad_ctrl = False
  xy = np.empty((episode.samples, 2))
  up = np.empty(episode.samples)
  root_quat = np.array(layout.root_quat)
  touches = np.zeros((steps, len(touch_adr)), bool) if record_touch else None
  for k in range(steps):
    if on_control_step is not None:
      on_control_step(k, d)
    touch = ctl.encode_touch(d.sensordata[touch_adr] * mask, controller, xp=np)
    if record_touch:
      touches[k] = touch > 0
    out = ctl.network(genome, touch, d.time, controller, xp=np)
    ctrl = ctl.targets(out, ctrl_range)
    if not np.isfinite(ctrl).all():  # C MuJoCo would zero it; in MJX it poisons the state
      bad_ctrl = True
      break
    d.ctrl[actuators] = ctrl
    for _ in range(episode.control_substeps):
      mujoco.mj_step(model, d)
    low = min(low, low_now())
    if (k + 1) % per_sample == 0:
      xy[(k + 1) // per_sample - 1] = d.qpos[root_xy]
      up[(k + 1) // per_sample - 1] = up_axis_z(d.qpos[root_quat])
  if on_control_step is not None and not bad_ctrl:
    on_control_step(steps, d)
  # C MuJoCo resets the state when it meets a bad acceleration; count that as diverged,
  # as a non-finite control is (MJX would carry the NaN into the state).
  reset = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0
  finite = bool(np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all() and not reset and not bad_ctrl)
  if bad_ctrl:
    xy[:] = np.nan
    up[:] = np.nan
  return Trajectory(xy=xy, start_xy=start, touch=touches, min_height=np.float64(low),
                    finite=np.bool_(finite), up=up)


def scenario_model(base: mujoco.MjModel, fields: dict) -> mujoco.MjModel:
  """A copy of ``base`` with one scenario's field values (those the MJX model gets).

  The fields already hold what ``mj_setConst`` derived for the damaged body, so no
  recompute is needed; the scenario's initial pose goes to :func:`rollout` (``qpos``).
  """
  m = copy.deepcopy(base)
  for name, value in fields.items():
    getattr(m, name)[...] = np.asarray(value, np.float64).reshape(getattr(m, name).shape)
  return m


# Per-process state of a pool worker: the robot it simulates (one at a time), its layout,
# and the model of the scenario it ran last.
_WORKER: dict = {}


def _init_worker():
  import signal
  signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle (it checkpoints)
  _WORKER.update(robot=None, models={})


def _run_block(task) -> list[Trajectory]:
  """Episodes of a block of genomes on one scenario, inside a pool worker."""
  robot_key, xml, controller, episode, key, fields, qpos, mask, genomes, record_touch = task
  w = _WORKER
  if w["robot"] is None or w["robot"][0] != robot_key:
    from mjx_recover.sim.robot import load_robot
    robot = load_robot(xml)
    w.update(robot=(robot_key, robot.mj_model, Layout.of(robot)), models={})
  _, model, layout = w["robot"]
  if key not in w["models"]:
    m = scenario_model(model, fields)
    w["models"] = {key: (m, mujoco.MjData(m))}  # one scenario at a time is enough
  m, d = w["models"][key]
  return [rollout(m, g, layout=layout, controller=controller, episode=episode,
                  touch_mask=mask, record_touch=record_touch, data=d, qpos=qpos) for g in genomes]


# This process's worker pools, by size. A worker imports MuJoCo, NumPy and the modules of
# one episode, not JAX or MJX; still, a pool serves every :class:`Pool` of that size open
# at once and, after :func:`keep_pools`, every later one too (the next experiment's, the
# next test's) until the process ends. Without it a pool ends with its last user, as an idle worker
# holds a few hundred MB (a notebook on a many-core machine would keep gigabytes).
_POOLS: dict = {}
_USERS: dict = {}  # size -> open Pool objects using it
_KEEP = [False]


def keep_pools(keep: bool = True) -> None:
  """Keep worker pools running between experiments until the process ends (the command
  line and the test suite do; :func:`end_pools` ends them sooner)."""
  _KEEP[0] = keep


def _shared_pool(processes: int):
  import multiprocessing as mp
  import signal
  import threading
  pool = _POOLS.get(processes)
  if pool is None:
    # The workers start with SIGINT ignored (an ignored signal stays ignored through exec,
    # and Python keeps it so), so a Ctrl-C while they import reaches only this process.
    # Here it is ignored only while the processes are launched (well under a second).
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
      pool = _POOLS[processes] = mp.get_context("spawn").Pool(processes, initializer=_init_worker)
      _ANSWERED.discard(processes)
    finally:
      if main:
        signal.signal(signal.SIGINT, previous)
  return pool


def _end(processes: int, stuck: bool = False) -> None:
  pool = _POOLS.pop(processes, None)
  if pool is None:
    return
  if not stuck:
    pool.terminate()
    pool.join()
    return
  # terminate() first takes the task queue's lock, which a stuck pool's dead worker took
  # with it: give it back (a multiprocessing Lock may be released by anyone). It then
  # drains the queue, which a worker killed mid-read can leave torn: the workers are then
  # killed here instead.
  workers = list(getattr(pool, "_pool", []))
  try:
    pool._inqueue._rlock.release()
  except (AttributeError, ValueError):
    pass
  try:
    pool.terminate()
    pool.join()
  except Exception:  # noqa: BLE001 - a torn queue: the pool is dropped, its workers killed
    for worker in workers:
      worker.kill()


def end_pools() -> None:
  """Ends this process's worker pools (at exit, or to give their memory back sooner)."""
  for processes in list(_POOLS):
    _end(processes)


# C MuJoCo runs this model at tens of thousands of physics steps a second a core; a map
# that has not answered at this rate (plus a minute) has lost a task.
SLOWEST_STEPS_PER_S = 2_000
MAP_TIMEOUT_FLOOR_S = 60.0
POOL_START_S = 120.0  # more for a pool's first answer: its workers import MuJoCo and JAX
_ANSWERED: set = set()  # the sizes whose current pool has answered a map


atexit.register(end_pools)


class Pool:
  """Closed-loop episodes in C MuJoCo over a pool of processes, batched like MJX's.

  ``rollouts`` takes the same stacked :class:`~mjx_recover.damage.Scenario` and the
  same ``(S, ..., G)`` genomes as the MJX evaluator and returns the same
  :class:`Trajectory` with the same axes: the GA does not know which engine ran.
  Workers are started with ``spawn`` (JAX's threads do not survive ``fork``), so a
  script that uses it needs the usual ``if __name__ == "__main__":`` guard. The worker
  processes are this process's pool of that size, shared with every other ``Pool``
  (each task names its robot and settings; see :func:`keep_pools`).
  """

  def __init__(self, xml: str, controller: ctl.ControllerConfig, episode: EpisodeConfig,
               processes: Optional[int] = None):
    import hashlib
    import json
    from mjx_recover.sim.robot import load_robot
    self.processes = processes or os.cpu_count() or 1
    self._settings = (str(xml), controller, episode)
    # The robot as its files are now: a worker that holds another loads it again.
    robot = load_robot(xml)
    fingerprint = json.dumps(robot.fingerprint(), sort_keys=True, default=str)
    self._steps = episode.physics_steps(robot.timestep)
    self._robot_key = hashlib.sha256(f"{xml}\n{fingerprint}".encode()).hexdigest()
    self._pool = _shared_pool(self.processes)
    _USERS[self.processes] = _USERS.get(self.processes, 0) + 1
    self._open = True

  def rollouts(self, scenarios, genomes: np.ndarray, record_touch: bool = False) -> Trajectory:
    genomes = np.asarray(genomes, np.float64)
    s = genomes.shape[0]
    batch = genomes.shape[1:-1]
    flat = genomes.reshape(s, -1, genomes.shape[-1])
    n = flat.shape[1]
    block = max(1, -(-s * n // (4 * self.processes)))
    fields = {k: np.asarray(v) for k, v in scenarios.fields.items()}
    qpos = np.asarray(scenarios.data0.qpos)
    masks = np.asarray(scenarios.touch_mask)
    tasks = []
    for i in range(s):
      f_i = {k: v[i] for k, v in fields.items()}
      key = hash(b"".join(v.tobytes() for v in f_i.values()) + qpos[i].tobytes() + masks[i].tobytes())
      for j in range(0, n, block):
        tasks.append((self._robot_key, *self._settings, key, f_i, qpos[i], masks[i], flat[i, j:j + block],
                      record_touch))
    trajs = [t for block_out in self._map(tasks, s * n) for t in block_out]
    stacked = Trajectory(*(None if trajs[0][k] is None else np.stack([t[k] for t in trajs])
                           for k in range(len(Trajectory._fields))))
    return Trajectory(*(None if a is None else a.reshape((s,) + batch + a.shape[1:]) for a in stacked))

  def _map(self, tasks: list, episodes: int) -> list:
    """``_run_block`` of every task on the workers. A pool that answers nothing for far
    longer than the work needs (a lost task: a worker gone while it held the task queue)
    is replaced and the tasks run again, once; rollouts are deterministic, so the answer
    is the one the first pool owed."""
    import multiprocessing as mp
    work = MAP_TIMEOUT_FLOOR_S + episodes * self._steps / (SLOWEST_STEPS_PER_S * self.processes)
    for attempt in range(2):
      timeout = work + (0 if self.processes in _ANSWERED else POOL_START_S)
      try:
        out = self._pool.map_async(_run_block, tasks).get(timeout)
        _ANSWERED.add(self.processes)
        return out
      except mp.TimeoutError:
        _end(self.processes, stuck=True)
        self._pool = _shared_pool(self.processes)
    raise RuntimeError(f"the C MuJoCo worker pool returned nothing for {timeout:.0f} s, twice")

  def close(self):
    """Ends the worker processes if no other ``Pool`` uses them and they are not kept
    (:func:`keep_pools`)."""
    if not self._open:
      return
    self._open = False
    _USERS[self.processes] -= 1
    if _USERS[self.processes] == 0 and not _KEEP[0]:
      _end(self.processes)

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()

