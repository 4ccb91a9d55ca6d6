"""What bounds an MJX-Warp physics step: the closed-loop episode of ``bench.py`` with one
part of the work taken away at a time (a lever table; on a GPU).

    python benchmarks/warp_levers.py [--sizes 25 1000] [--seconds 2]

Rows: the package's settings (Newton solver at 8 iterations, line search 8); the solver at
4 and at 1 iteration (1 line-search step); contacts off (the robot falls through the floor:
no collision, fewer constraint rows); every constraint off (no solver at all); and JAX
instead of Warp capturing the CUDA graphs. Each prints ms per physics step and its ratio to
the first row at the same batch, in one process (the machine is noisy).
"""

import argparse
import copy
import dataclasses
import os
import pathlib
import sys

import mujoco

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from benchmarks.bench import time_rollouts  # noqa: E402
from mjx_recover.sim import damage as dmg  # noqa: E402
from mjx_recover.config import Config  # noqa: E402
from mjx_recover.evolution import evaluators  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402


def variant(robot, iterations=None, ls=None, disable=0):
  m = copy.deepcopy(robot.mj_model)
  if iterations is not None:
    m.opt.iterations, m.opt.ls_iterations = iterations, ls
  m.opt.disableflags |= disable
  return dataclasses.replace(robot, mj_model=m)


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--sizes", type=int, nargs="+", default=[25, 1000])
  p.add_argument("--seconds", type=float, default=2.0)
  args = p.parse_args()
  import jax
  robot = load_robot()
  flags = mujoco.mjtDisableBit
  levers = [("package settings (8 iterations, ls 8)", {}, None),
            ("solver 4 iterations, ls 4", {"iterations": 4, "ls": 4}, None),
            ("solver 1 iteration, ls 1", {"iterations": 1, "ls": 1}, None),
            ("contacts off", {"disable": flags.mjDSBL_CONTACT}, None),
            ("constraints off (no solver)", {"disable": flags.mjDSBL_CONSTRAINT}, None),
            ("JAX captures the graphs", {}, "jax")]
  base = {}
  print(f"{jax.devices()[0].device_kind}; closed-loop episode of {args.seconds} s")
  print("| lever | batch | ms per step | ratio to package settings |\n| --- | --- | --- | --- |")
  for name, change, graph in levers:
    if graph:
      os.environ["MJX_RECOVER_WARP_GRAPH"] = graph
    else:
      os.environ.pop("MJX_RECOVER_WARP_GRAPH", None)
    ev = evaluators.Evaluator(variant(robot, **change), Config(episode_seconds=args.seconds), "distance_x",
                      impl="warp")
    sc = dmg.stack([dmg.scenario(ev.robot, dmg.INTACT)])
    run = jax.jit(ev._rollouts)
    for n in args.sizes:
      _, dt, _, _ = time_rollouts(run, sc, n)
      ms = 1e3 * dt / ev.physics_steps
      base.setdefault(n, ms)
      print(f"| {name} | {n} | {ms:.3f} | {ms / base[n]:.2f} |", flush=True)
    ev.close()


if __name__ == "__main__":
  main()
