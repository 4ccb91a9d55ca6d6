"""The C MuJoCo worker pool: shared by every Pool of a process, and replaced when it hangs."""

import os
import signal
import time

import numpy as np

from mjx_recover.config import Config
from mjx_recover.sim import damage as dmg
from mjx_recover.sim import mujoco_backend as mb


def test_a_pool_whose_worker_died_holding_the_task_queue_is_replaced(robot, monkeypatch):
  """An idle worker waits for tasks holding the task queue's lock; killed there, it takes
  the lock with it and the pool's new worker waits for it forever (the hang this guards
  against: both workers waiting on that lock, the parent waiting for their answers). The
  map times out, a fresh pool answers, and the answer is the first pool's, bit for bit."""
  cfg = Config(episode_seconds=2.0)
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  genomes = np.random.default_rng(0).uniform(-1, 1, (1, 2, 32))
  pool = mb.Pool(robot.xml_path, cfg.controller, cfg.episode, processes=1)
  first = pool.rollouts(sc, genomes)
  other = mb.Pool(robot.xml_path, cfg.controller, cfg.episode, processes=1)
  assert other._pool is pool._pool  # shared
  other.close()
  stuck = pool._pool
  time.sleep(0.5)  # the worker is back waiting on the queue
  os.kill(stuck._pool[0].pid, signal.SIGKILL)
  monkeypatch.setattr(mb, "MAP_TIMEOUT_FLOOR_S", 3.0)

  def hung(*_):
    raise AssertionError("the map hung: the stuck pool was not replaced")

  previous = signal.signal(signal.SIGALRM, hung)
  signal.alarm(240)
  try:
    again = pool.rollouts(sc, genomes)
  finally:
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)
  assert pool._pool is not stuck and mb._POOLS[1] is pool._pool
  for a, b in zip(first, again):
    if a is not None:
      np.testing.assert_array_equal(a, b)
  assert np.abs(first.xy[0, 0] - first.xy[0, 1]).max() > 1e-3  # two genomes, two gaits
  pool.close()


def test_unless_kept_a_pool_ends_with_its_last_user(robot, monkeypatch):
  monkeypatch.setattr(mb, "_KEEP", [False])  # a notebook's default; the CLI and tests keep them
  cfg = Config(episode_seconds=2.0)
  a, b = (mb.Pool(robot.xml_path, cfg.controller, cfg.episode, processes=1) for _ in range(2))
  assert a._pool is b._pool
  workers = list(a._pool._pool)
  a.close()
  a.close()  # a second close changes nothing
  assert mb._POOLS[1] is b._pool and all(w.is_alive() for w in workers)
  b.close()
  assert 1 not in mb._POOLS and not any(w.is_alive() for w in workers)


def test_a_worker_runs_episodes_without_importing_jax_or_mjx(robot):
  """A pool's workers start in well under a second because they import MuJoCo and NumPy
  only: an episode in one of them leaves JAX and MJX unimported there."""
  cfg = Config(episode_seconds=2.0)
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  with mb.Pool(robot.xml_path, cfg.controller, cfg.episode, processes=1) as pool:
    traj = pool.rollouts(sc, np.random.default_rng(0).uniform(-1, 1, (1, 1, 32)))
    assert np.isfinite(traj.xy).all()
    imported = pool._pool.apply(eval, ("[m for m in ('jax', 'mujoco.mjx') if m in __import__('sys').modules]",))
  assert imported == []
