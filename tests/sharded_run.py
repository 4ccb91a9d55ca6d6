"""Helper of test_devices.py, run in one process with 2 forced CPU devices:

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python tests/sharded_run.py CLI_OUT RESUME_DIR

First the tiny intact job of the CLI into CLI_OUT (what two processes of one device each
must reproduce bit for bit); then, with the same compiled programs, resumes the tiny
intact gait from the checkpoints in RESUME_DIR (written on one device) and finishes it;
then scores 28 fixed genomes with the rollout batch sharded 14 per device. Prints the
numbers as JSON, last.
"""

import json
import pathlib
import sys

import jax
import numpy as np

from mjx_recover import checkpoint as ck
from mjx_recover import cli
from mjx_recover import damage as dmg
from mjx_recover import experiment as ex
from mjx_recover.robot import load_robot

# The CLI job and the resumed gait share population, chunk and episode: one set of programs.
CLI_ARGS = ["-m", "mjx_recover.run", "--experiment", "intact", "--population", "8", "--generations", "2",
            "--chunk", "2", "--episode-seconds", "2", "--checkpoint-every", "2", "--backend", "mjx"]
TINY = dict(population=8, generations=4, chunk=2, episode_seconds=2.0, recovery_runs=2, backend="mjx")
GENOMES, PER_DEVICE = 28, 14


def genomes() -> np.ndarray:
  return np.random.default_rng(0).uniform(-1, 1, (1, GENOMES, 32)).astype(np.float32)


def fitness(ev: ex.Evaluator, x: np.ndarray) -> np.ndarray:
  sc = ev.place(dmg.stack([dmg.scenario(ev.robot, dmg.INTACT)]))
  return np.asarray(jax.jit(ev._fitness)(sc, None, ev.place(x)))


def intact(results: pathlib.Path, cfg: ex.Config):
  meta = {"phase": "intact", "config": cfg.to_dict()}
  return ex.evolve_intact(load_robot(), cfg, checkpoints=ck.Checkpoints(results, "intact", meta, every=2))


if __name__ == "__main__":
  if cli.main([*CLI_ARGS[2:], "--out", sys.argv[1]]) != 0:
    sys.exit("the CLI job failed")
  cfg = ex.Config(**TINY)
  res = intact(pathlib.Path(sys.argv[2]), cfg)
  ev = ex.Evaluator(load_robot(), cfg, "distance_x")
  print(json.dumps({"devices": jax.device_count(), "mesh": ev.mesh.size, "resumed_from": res.evolve.resumed_from,
                    "best": res.evolve.history.best[:, 0, 0].tolist(), "distance": res.distance_x,
                    "fitness": fitness(ev, genomes()).tolist()}))
