"""Several processes through jax.distributed, on localhost with one CPU device each.

Two processes (gloo collectives between them) run the tiny intact experiment through
the CLI; one process with two forced CPU devices runs the same. Both shard the batch
over a 2-device mesh and so compile the same per-device program, so the results are
compared bit for bit (against one device they would differ in the last bits, which the
chaotic gait amplifies: see test_sharding.py). A 2-process recovery (`--experiment
recover --damage 5`) was checked the same way by hand, bit-identical too, but takes
three minutes on two cores, so the suite runs the intact gait only.
"""

import json
import os
import socket
import subprocess
import sys

import numpy as np

from mjx_recover import cli

ARGS = ["-m", "mjx_recover.run", "--experiment", "intact", "--population", "8", "--generations", "2",
        "--chunk", "2", "--episode-seconds", "2", "--checkpoint-every", "2", "--backend", "mjx"]


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def clean_env(**extra) -> dict:
  env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_") and k != "XLA_FLAGS"}
  return {**env, **extra}


def test_two_processes_give_the_results_of_one_process_with_two_devices(tmp_path):
  out = tmp_path / "two_processes"
  hosts = ["--out", str(out), "--coordinator", f"localhost:{free_port()}", "--num-processes", "2"]
  procs = [subprocess.Popen([sys.executable, *ARGS, *hosts, "--process-id", str(i)], env=clean_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (1, 0)]
  try:
    outputs = [p.communicate(timeout=600) for p in procs]
  finally:
    for p in procs:
      p.kill()
  for p, (stdout, stderr) in zip(procs, outputs):
    assert p.returncode == 0, stderr[-3000:]
  worker, coordinator = outputs[0][0], outputs[1][0]
  assert "intact gait:" in coordinator and "x2 over 2 processes" in coordinator
  assert "intact gait:" not in worker  # process 0 reports, the other only computes

  ref = tmp_path / "one_process"
  proc = subprocess.run([sys.executable, *ARGS, "--out", str(ref)], capture_output=True, text=True,
                        timeout=600, env=clean_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))
  assert proc.returncode == 0, proc.stderr[-3000:]

  two, one = (json.loads((d / "summary.json").read_text()) for d in (out, ref))
  assert two["device"]["processes"] == 2 and one["device"]["processes"] == 1
  assert two["device"]["count"] == one["device"]["count"] == 2
  for key in set(one) - {"timing", "device"}:
    assert two[key] == one[key], key
  with np.load(out / "intact.npz") as a, np.load(ref / "intact.npz") as b:
    assert sorted(a.files) == sorted(b.files)
    for name in a.files:
      np.testing.assert_array_equal(a[name], b[name], err_msg=name)
  assert sorted(p.name for p in (out / "checkpoints" / "intact").iterdir()) == ["0", "2"]


def test_processes_refuse_an_existing_results_folder_before_connecting(tmp_path, capsys):
  (tmp_path / "old.txt").write_text("earlier results")
  # No process 1 ever starts: were the folder checked after jax.distributed.initialize,
  # this would wait for it until the connection timeout instead of answering at once.
  code = cli.main(["--experiment", "intact", "--out", str(tmp_path), "--backend", "mjx",
                   "--coordinator", f"localhost:{free_port()}", "--num-processes", "2", "--process-id", "0"])
  assert code == 2
  assert "already holds results" in capsys.readouterr().err
  assert [p.name for p in tmp_path.iterdir()] == ["old.txt"]
