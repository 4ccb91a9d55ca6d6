"""Speed levers of the MJX rollout, each timed in its own process on the same card.

    python benchmarks/levers.py [--sizes 50 2000] [--seconds 10] [--variants NAME ...]

Each variant changes one thing against ``baseline`` (the package's defaults: 10 ms
Euler, Newton 4 iterations / 8 line-search, control every 2 steps, no unroll); XLA
flag variants set ``XLA_FLAGS`` before JAX starts. Prints one JSON line per variant
and a table of env-steps/s and ms per physics step, with the ratio to the baseline
measured in the same call. Physics steps count as env-steps whatever the timestep, so
the 20 ms variant is compared by simulated seconds per wall second as well.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from bench import time_rollouts  # noqa: E402 (benchmarks/ is this script's folder)

COMMAND_BUFFERS = "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
# name -> (model options, config changes, XLA_FLAGS)
VARIANTS = {
    "baseline": ({}, {}, ""),
    "newton_1it_4ls": ({"iterations": 1, "ls_iterations": 4}, {}, ""),
    "newton_2it_4ls": ({"iterations": 2, "ls_iterations": 4}, {}, ""),
    "newton_4it_4ls": ({"ls_iterations": 4}, {}, ""),
    "newton_4it_2ls": ({"ls_iterations": 2}, {}, ""),
    "no_eulerdamp": ({"disableflags": "EULERDAMP"}, {}, ""),
    "cg_4it": ({"solver": "CG"}, {}, ""),
    "unroll_5": ({}, {"unroll": 5}, ""),
    "dt_20ms": ({"timestep": 0.02}, {"control_substeps": 1}, ""),
    "command_buffers": ({}, {}, COMMAND_BUFFERS),
    "best_combo": ({"iterations": 1, "ls_iterations": 4}, {"unroll": 5}, COMMAND_BUFFERS),
}


COMPARED = 256  # genomes whose distances are compared with the baseline's


def measure(name: str, sizes, seconds: float) -> dict:
  import jax
  import mujoco

  from mjx_recover.sim import damage as dmg
  from mjx_recover.config import Config
  from mjx_recover.evolution import evaluators
  from mjx_recover.sim.robot import load_robot
  options, changes, _ = VARIANTS[name]
  robot = load_robot()
  opt = robot.mj_model.opt
  for key, value in options.items():
    if key == "solver":
      value = getattr(mujoco.mjtSolver, f"mjSOL_{value}")
    if key == "disableflags":
      value = opt.disableflags | getattr(mujoco.mjtDisableBit, f"mjDSBL_{value}")
    setattr(opt, key, value)
  cfg = Config(episode_seconds=seconds, backend="mjx", **changes)
  ev = evaluators.Evaluator(robot, cfg, "distance_x")
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  run = jax.jit(ev._rollouts)
  rows = {}
  for n in sizes:
    compile_s, dt, out, exe = time_rollouts(run, sc, n)
    steps = ev.physics_steps
    hlo = exe.as_text()
    rows[str(n)] = {"compile_s": compile_s, "episode_s": dt, "steps_per_s": n * steps / dt,
                    "ms_per_step": 1e3 * dt / steps, "sim_s_per_s": n * seconds / dt,
                    "finite": float(out.finite.mean()),
                    # Size of the compiled program: kernels launched per step are what a
                    # latency-bound GPU pays for.
                    "hlo_fusions": hlo.count(" fusion("), "hlo_whiles": hlo.count(" while("),
                    # The same genomes in every variant: how far the lever moves the physics.
                    "distance_x": np.asarray(out.displacement[0, :COMPARED, 0]).tolist()}
  return {"variant": name, "device": jax.devices()[0].device_kind, "jax": jax.__version__,
          "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows}


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--sizes", type=int, nargs="+", default=[50, 2000])
  p.add_argument("--seconds", type=float, default=10.0)
  p.add_argument("--variants", nargs="+", default=list(VARIANTS))
  p.add_argument("--one", help=argparse.SUPPRESS)
  args = p.parse_args()
  if args.one:
    print("RESULT " + json.dumps(measure(args.one, args.sizes, args.seconds)), flush=True)
    return
  results = []
  for name in args.variants:
    flags = VARIANTS[name][2]
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " " + flags).strip()}
    proc = subprocess.run([sys.executable, __file__, "--one", name, "--seconds", str(args.seconds),
                           "--sizes", *map(str, args.sizes)], capture_output=True, text=True, env=env)
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if proc.returncode or not line:
      print(f"{name}: failed: {proc.stderr.strip().splitlines()[-1:]}", flush=True)
      continue
    results.append(json.loads(line[0][7:]))
    print(line[0][7:], flush=True)
  base = next((r for r in results if r["variant"] == "baseline"), None)
  print()
  print("| variant | batch | env-steps/s | ms/step | sim-s/s | vs baseline | compile s | finite | fusions | whiles "
        "| median abs change of distance (m) |")
  print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
  for r in results:
    for n, row in r["rows"].items():
      ratio = row["sim_s_per_s"] / base["rows"][n]["sim_s_per_s"] if base else float("nan")
      moved = (np.nanmedian(np.abs(np.subtract(row["distance_x"], base["rows"][n]["distance_x"])))
               if base else float("nan"))
      print(f"| {r['variant']} | {n} | {row['steps_per_s']:,.0f} | {row['ms_per_step']:.3f} | "
            f"{row['sim_s_per_s']:,.0f} | {ratio:.2f}x | {row['compile_s']:.1f} | {row['finite']:.3f} | "
            f"{row['hlo_fusions']} | {row['hlo_whiles']} | {moved:.4f} |")


if __name__ == "__main__":
  main()
