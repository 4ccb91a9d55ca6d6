"""Helper of test_devices.py, run in one process with 2 forced CPU devices:

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python tests/sharded_run.py RUN_DIR

Runs the tiny intact job of the CLI into RUN_DIR on 2 devices, checkpointed every 2
generations: what two processes of one device each, resuming its checkpoint of
generation 2, must reproduce bit for bit. Then, with the same rollout code, scores 28
fixed genomes with the rollout batch sharded 14 per device. Prints the numbers as JSON,
last.
"""

import json
import shutil
import sys

import jax
import numpy as np

from mjx_recover.storage import checkpoint as ck
from mjx_recover import cli
from mjx_recover.storage import results as rs
from mjx_recover.sim import damage as dmg
from mjx_recover.config import Config
from mjx_recover.evolution import evaluators
from mjx_recover.sim.robot import load_robot

TINY = dict(population=8, generations=4, chunk=2, episode_seconds=2.0, recovery_runs=2, backend="mjx")
CLI_ARGS = ["-m", "mjx_recover.run", "--experiment", "intact", "--population", "8", "--generations", "4",
            "--chunk", "2", "--episode-seconds", "2", "--recovery-runs", "2", "--checkpoint-every", "2",
            "--backend", "mjx"]
GENOMES = 28  # 14 a device


def genomes() -> np.ndarray:
  return np.random.default_rng(0).uniform(-1, 1, (1, GENOMES, 32)).astype(np.float32)


def fitness(ev: evaluators.Evaluator, x: np.ndarray) -> np.ndarray:
  sc = ev.place(dmg.stack([dmg.scenario(ev.robot, dmg.INTACT)]))
  return np.asarray(jax.jit(ev._fitness)(sc, None, ev.place(x)))


def interrupted(finished, folder):
  """A copy of a finished CLI run as it stood when stopped after generation 2's checkpoint."""
  shutil.copytree(finished, folder)
  shutil.rmtree(folder / ck.FOLDER / "intact" / str(TINY["generations"]))
  for path in folder.iterdir():
    if path.name not in (rs.RUN, ck.FOLDER):
      path.unlink()
  return folder


if __name__ == "__main__":
  if cli.main([*CLI_ARGS[2:], "--out", sys.argv[1]]) != 0:
    sys.exit("the CLI job failed")
  ev = evaluators.Evaluator(load_robot(), Config(**TINY), "distance_x")
  print(json.dumps({"devices": jax.device_count(), "mesh": ev.mesh.size, "fitness": fitness(ev, genomes()).tolist()}))
