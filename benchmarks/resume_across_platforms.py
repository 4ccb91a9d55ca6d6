"""A checkpoint written on the accelerator, resumed on the CPU of the same machine.

    python benchmarks/resume_across_platforms.py [--generations 4]

Evolves a --quick intact gait with the MJX backend on the default device (a GPU where
there is one), checkpointing every 2 generations; drops its last checkpoint and
summary, as if it had been killed there, and resumes the run with JAX_PLATFORMS=cpu.
Prints what both saw and whether the restored history is the accelerator's.
"""

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

import numpy as np


def run(args, env=None):
  proc = subprocess.run([sys.executable, "-m", "mjx_recover.run", *args], capture_output=True, text=True,
                        env={**os.environ, **(env or {})})
  if proc.returncode:
    sys.exit(f"failed ({proc.returncode}): {' '.join(args)}\n{proc.stderr[-2000:]}")
  return proc.stdout


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--generations", type=int, default=4)
  args = p.parse_args()
  root = pathlib.Path(tempfile.mkdtemp(prefix="resume_platforms_"))
  out = root / "run"
  first = run(["--experiment", "intact", "--quick", "--backend", "mjx", "--generations", str(args.generations),
               "--chunk", "2", "--checkpoint-every", "2", "--out", str(out)])
  done = json.loads((out / "summary.json").read_text())
  full = np.load(out / "intact.npz")["best_fitness"][:, 0]
  shutil.rmtree(out / "checkpoints" / "intact" / str(args.generations))
  for name in ("summary.json", "intact.npz"):
    (out / name).unlink()
  second = run(["--resume", str(out)], env={"JAX_PLATFORMS": "cpu"})
  resumed = json.loads((out / "summary.json").read_text())
  best = np.load(out / "intact.npz")["best_fitness"][:, 0]
  kept = args.generations - 2
  print(json.dumps({
      "first_device": done["device"], "resumed_device": resumed["device"],
      "resumed_from": resumed["resumed_from"],
      "history_restored_exactly": bool(np.array_equal(best[:kept], full[:kept])),
      "best_first": full.tolist(), "best_resumed": best.tolist(),
      "distance_first": done["intact"]["distance_x"], "distance_resumed": resumed["intact"]["distance_x"]}))
  print(first.splitlines()[0], "|", second.splitlines()[0])


if __name__ == "__main__":
  main()
