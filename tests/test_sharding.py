"""Several devices: the rollout batch sharded over 4 forced CPU devices, and a checkpoint
written on one device resumed on four.

Results are not bit-identical across device counts on XLA:CPU: the compiler emits
different code for a different batch shape, and even the SPMD-partitioned program of 7
rollouts per device differs in the last bits from a one-device program of 7 (checked:
all 28 distances differ, median by ~4e-6 m). The reflex gait is chaotic, so a few
rollouts part by millimetres (up to ~9 mm over 2 s), and a GA run's selection, hence
the whole evolution, then differs. Within one device count runs are bit-reproducible
(test_experiment.py, test_checkpoint.py). So the check here is that sharded rollouts
compute the same physics for the same genomes: a sharding bug (genomes or scenarios
mixed up across devices) moves distances by tenths of metres.
"""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
from sharded_run import GENOMES, PER_DEVICE, TINY, fitness, genomes, intact

from mjx_recover import checkpoint as ck
from mjx_recover import experiment as ex


def test_four_devices_shard_exactly_and_resume_a_one_device_checkpoint(tmp_path, robot):
  cfg = ex.Config(**TINY)
  one = tmp_path / "one"
  reference = intact(one, cfg)  # this process: one CPU device
  four = tmp_path / "four"
  shutil.copytree(one, four)
  shutil.rmtree(four / ck.FOLDER / "intact" / str(TINY["generations"]))  # resume from generation 2
  env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
  proc = subprocess.run([sys.executable, os.path.join(os.path.dirname(__file__), "sharded_run.py"), str(four)],
                        capture_output=True, text=True, env=env, timeout=900)
  assert proc.returncode == 0, proc.stderr[-3000:]
  sharded = json.loads(proc.stdout.strip().splitlines()[-1])
  assert sharded["devices"] == 4 and sharded["mesh"] == 4 and sharded["resumed_from"] == 2
  # The restored generations are the one-device run's; the best never gets worse after.
  best = np.array(sharded["best"])
  np.testing.assert_array_equal(best[:2], reference.evolve.history.best[:2, 0, 0])
  assert np.all(np.diff(best) >= 0)
  # Sharded rollouts compute the per-device batches' physics, up to float rounding.
  ev = ex.Evaluator(robot, cfg, "distance_x")
  x = genomes()
  blocks = np.concatenate([fitness(ev, x[:, i:i + PER_DEVICE]) for i in range(0, GENOMES, PER_DEVICE)], axis=1)
  diff = np.abs(np.array(sharded["fitness"]) - blocks)
  assert np.median(diff) < 1e-4 and diff.max() < 0.02, diff
  assert np.abs(blocks - np.roll(blocks, 1)).min() > 1e-3  # a mix-up of genomes would show
