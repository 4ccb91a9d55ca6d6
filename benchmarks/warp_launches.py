"""How many Warp kernels one MJX-Warp physics step launches: the closed-loop episode of
``bench.py`` with every ``warp.launch`` counted (Warp's CPU build runs the same Python
launch sequence as its CUDA build; on a GPU the kernels are replayed from a graph).

    python benchmarks/warp_launches.py [--worlds 4] [--seconds 2]

Prints launches per physics step, split into the Newton solver's loop (kernels launched
more than once a step) and the rest, and the most frequent kernels. With a step's GPU
latency (``bench.py``), latency / launches is the cost of one dependent kernel.
"""

import argparse
import collections
import pathlib
import sys

import jax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mjx_recover.sim import damage as dmg  # noqa: E402
from mjx_recover.config import Config  # noqa: E402
from mjx_recover.evolution import evaluators  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--worlds", type=int, default=4)
  p.add_argument("--seconds", type=float, default=2.0)
  args = p.parse_args()
  import warp
  from warp._src import context
  calls = collections.Counter()
  launch = context.launch

  def counted(kernel, *a, **k):
    calls[getattr(kernel, "key", str(kernel))] += 1
    return launch(kernel, *a, **k)

  context.launch = warp.launch = counted  # launch_tiled goes through launch
  robot = load_robot()
  ev = evaluators.Evaluator(robot, Config(episode_seconds=args.seconds), "distance_x", impl="warp")
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  g = jax.random.uniform(jax.random.key(0), (1, args.worlds, 32), minval=-1, maxval=1)
  run = jax.jit(ev._rollouts)
  jax.block_until_ready(run(sc, g))  # compile, load the modules
  calls.clear()
  jax.block_until_ready(run(sc, g))
  per = {k: v / ev.physics_steps for k, v in calls.items()}
  loop = {k: v for k, v in per.items() if v > 1.5}
  print(f"{sum(per.values()):.1f} kernel launches per physics step ({args.worlds} worlds, {args.seconds} s, "
        f"random genomes): {sum(loop.values()):.1f} in the solver loop ({len(loop)} kernels), "
        f"{sum(per.values()) - sum(loop.values()):.1f} outside it")
  for k, v in sorted(per.items(), key=lambda kv: -kv[1])[:8]:
    print(f"  {v:5.2f}  {k}")
  ev.close()


if __name__ == "__main__":
  main()
