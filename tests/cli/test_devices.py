"""Several devices and several processes, on CPU devices.

One process with two forced CPU devices (run once for the module) runs the tiny intact
job of the CLI, checkpointed every 2 generations, its rollout batch sharded over its
2-device mesh. A copy of its folder as it stood at generation 2 is the interrupted run
that other layouts resume. Against it:

* two processes through ``jax.distributed`` (localhost, gloo collectives, one CPU device
  each) resume the same run. Both shard the batch over a 2-device mesh and so compile
  the same per-device program: the results must agree bit for bit. A 2-process recovery
  (``--experiment recover --damage 5``) was checked the same way by hand, bit-identical
  too, but takes three minutes on two cores, so the suite runs the intact gait only.
* C MuJoCo in this process' worker pool, on the genomes of the sharded run's last
  checkpoint. Results are not
  bit-identical across device counts on XLA:CPU: the compiler emits different code for
  a different batch shape, and even an SPMD-partitioned program differs in the last bits
  from a one-device program of the same per-device size. The reflex gait is chaotic, so a
  few rollouts part by millimetres over 2 s, and a GA run's selection, hence the whole
  evolution, then differs. Within one device count runs are bit-reproducible
  (test_evolve.py, test_checkpoint.py). So the check is that the sharded evolution scored
  each genome with the physics C MuJoCo computes for it (the MJCF's solve converges, so
  the engines agree to float32 rounding until the chaos grows it): a sharding bug
  (genomes or scenarios mixed up across devices) moves distances by tenths of metres.
  C MuJoCo is the reference because it compiles nothing; a one-device MJX program would
  cost a compile, and so would scoring other genomes on the mesh.

No one-device MJX run is made here: each device layout compiles the job's programs
afresh (~25 s each on 2 cores), and the layouts' caches cannot be shared (the cache key
holds the device assignment). That a one-device checkpoint resumes on a 2-device mesh is
therefore not checked here; restoring onto a mesh of another layout is (the two
processes restore the 2-device process' checkpoint).
"""

import json
import os
import shutil
import socket
import subprocess
import sys

import numpy as np
import orbax.checkpoint as ocp
import pytest
from conftest import TINY, TINY_ARGS

from mjx_recover import cli
from mjx_recover.config import Config
from mjx_recover.evolution import evaluators
from mjx_recover.sim import damage as dmg
from mjx_recover.storage import checkpoint as ck
from mjx_recover.storage import results as rs

CLI_ARGS = ["--experiment", "intact", *TINY_ARGS, "--backend", "mjx"]


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def clean_env(**extra) -> dict:
  env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_") and k != "XLA_FLAGS"}
  return {**env, **extra}


def interrupted(finished, folder):
  """A copy of a finished CLI run as it stood when stopped after generation 2's checkpoint."""
  shutil.copytree(finished, folder)
  shutil.rmtree(folder / ck.FOLDER / "intact" / str(TINY["generations"]))
  for path in folder.iterdir():
    if path.name not in (rs.RUN, ck.FOLDER):
      path.unlink()
  return folder


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
  """The 2-device process' run, the same as it stood when stopped after generation 2,
  and that process' printed text."""
  tmp = tmp_path_factory.mktemp("devices")
  out = tmp / "one_process"
  proc = subprocess.run([sys.executable, "-m", "mjx_recover.run", *CLI_ARGS, "--out", str(out)],
                        capture_output=True, text=True, timeout=900,
                        env=clean_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))
  assert proc.returncode == 0, proc.stderr[-3000:]
  return out, interrupted(out, tmp / "stopped"), proc.stdout


@pytest.mark.slow
def test_two_processes_give_the_results_of_one_process_with_two_devices(tmp_path, two_devices):
  ref, stopped, _ = two_devices
  out = tmp_path / "two_processes"
  shutil.copytree(stopped, out)
  hosts = ["--resume", str(out), "--coordinator", f"localhost:{free_port()}", "--num-processes", "2"]
  procs = [subprocess.Popen([sys.executable, "-m", "mjx_recover.run", *hosts, "--process-id", str(i)],
                            env=clean_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
           for i in (1, 0)]
  try:
    outputs = [p.communicate(timeout=600) for p in procs]
  finally:
    for p in procs:
      p.kill()
  for p, (stdout, stderr) in zip(procs, outputs):
    assert p.returncode == 0, stderr[-3000:]
  worker, coordinator = outputs[0][0], outputs[1][0]
  assert "intact gait: resumed from the checkpoint of generation 2" in coordinator
  assert "x2 over 2 processes" in coordinator
  assert "intact gait:" not in worker  # process 0 reports, the other only computes

  two, one = (json.loads((d / "summary.json").read_text()) for d in (out, ref))
  assert two["device"]["processes"] == 2 and one["device"]["processes"] == 1
  assert two["device"]["count"] == one["device"]["count"] == 2
  assert two["resumed_from"] == 2 and one["resumed_from"] == 0
  for key in set(one) - {"timing", "device", "resumed_from"}:
    assert two[key] == one[key], key
  with np.load(out / "intact.npz") as a, np.load(ref / "intact.npz") as b:
    assert sorted(a.files) == sorted(b.files)
    for name in a.files:
      np.testing.assert_array_equal(a[name], b[name], err_msg=name)
  assert sorted(p.name for p in (out / "checkpoints" / "intact").iterdir()) == ["0", "2", "4"]


@pytest.mark.slow
def test_two_devices_shard_the_rollouts_exactly(robot, two_devices):
  out, _, printed = two_devices
  summary = json.loads((out / "summary.json").read_text())
  assert summary["device"]["count"] == 2 and "device: cpu (cpu) x2" in printed
  with np.load(out / "intact.npz") as a:
    best = a["best_fitness"][:, 0]
  assert best.shape == (TINY["generations"],) and np.all(np.diff(best) >= 0)  # elitism across the mesh
  # The last checkpoint's population and the fitness the sharded evolution gave each of its
  # genomes (survivors scored in earlier generations, offspring in the last).
  state = ocp.StandardCheckpointer().restore(out / ck.FOLDER / "intact" / str(TINY["generations"]) / "state")
  genomes, sharded = np.unique(np.asarray(state["population"])[0, 0], axis=0, return_index=True)
  sharded = np.asarray(state["fitness"])[0, 0][sharded]
  with evaluators.PoolEvaluator(robot, Config(**{**TINY, "backend": "mujoco"}), "distance_x") as ev:
    c_mujoco = np.asarray(ev._fitness(dmg.stack([dmg.scenario(robot, dmg.INTACT)]), None, genomes[None]))[0]
  # Sharded rollouts compute C MuJoCo's physics up to float rounding, which the chaotic 2 s
  # gait grows on a few genomes (evolved ones more than random ones: one of 7 ends 9 cm
  # off); a mix-up of genomes would be off on most.
  diff = np.abs(sharded - c_mujoco)
  assert len(genomes) >= 5 and np.median(diff) < 5e-3 and np.mean(diff < 5e-3) > 0.6 and diff.max() < 0.3, diff
  # ... and each is nearest its own genome's distance, of all of them (a mix-up would not be)
  assert np.mean(np.argmin(np.abs(sharded[:, None] - c_mujoco[None]), 1) == np.arange(len(genomes))) > 0.6


def test_processes_refuse_an_existing_results_folder_before_connecting(tmp_path, capsys):
  (tmp_path / "old.txt").write_text("earlier results")
  # No process 1 ever starts: were the folder checked after jax.distributed.initialize,
  # this would wait for it until the connection timeout instead of answering at once.
  code = cli.main(["--experiment", "intact", "--out", str(tmp_path), "--backend", "mjx",
                   "--coordinator", f"localhost:{free_port()}", "--num-processes", "2", "--process-id", "0"])
  assert code == 2
  assert "already holds results" in capsys.readouterr().err
  assert [p.name for p in tmp_path.iterdir()] == ["old.txt"]
