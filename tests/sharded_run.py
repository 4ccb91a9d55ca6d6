"""Helper of test_sharding.py, run with 4 forced CPU devices:

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/sharded_run.py RESULTS_DIR

Resumes the tiny intact gait from the checkpoints in RESULTS_DIR (written on one
device) and finishes it; then scores 28 fixed genomes with the rollout batch sharded
7 per device. Prints the numbers as JSON.
"""

import json
import pathlib
import sys

import jax
import numpy as np

from mjx_recover import checkpoint as ck
from mjx_recover import damage as dmg
from mjx_recover import experiment as ex
from mjx_recover.robot import load_robot

TINY = dict(population=8, generations=4, chunk=2, episode_seconds=2.0, recovery_runs=2, backend="mjx")
GENOMES, PER_DEVICE = 28, 7


def genomes() -> np.ndarray:
  return np.random.default_rng(0).uniform(-1, 1, (1, GENOMES, 32)).astype(np.float32)


def fitness(ev: ex.Evaluator, x: np.ndarray) -> np.ndarray:
  sc = ev.place(dmg.stack([dmg.scenario(ev.robot, dmg.INTACT)]))
  return np.asarray(jax.jit(ev._fitness)(sc, None, ev.place(x)))


def intact(results: pathlib.Path, cfg: ex.Config):
  meta = {"phase": "intact", "config": cfg.to_dict()}
  return ex.evolve_intact(load_robot(), cfg, checkpoints=ck.Checkpoints(results, "intact", meta, every=2))


if __name__ == "__main__":
  cfg = ex.Config(**TINY)
  res = intact(pathlib.Path(sys.argv[1]), cfg)
  ev = ex.Evaluator(load_robot(), cfg, "distance_x")
  print(json.dumps({"devices": jax.device_count(), "mesh": ev.mesh.size, "resumed_from": res.evolve.resumed_from,
                    "best": res.evolve.history.best[:, 0, 0].tolist(), "distance": res.distance_x,
                    "fitness": fitness(ev, genomes()).tolist()}))
