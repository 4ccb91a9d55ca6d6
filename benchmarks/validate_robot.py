"""1,000 random genomes over full 10 s episodes: no NaN, no body part through the floor.

    python benchmarks/validate_robot.py [--genomes 1000]
"""

import argparse
import pathlib
import sys

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mjx_recover.sim import damage as dmg  # noqa: E402
from mjx_recover.config import Config  # noqa: E402
from mjx_recover.evolution import evaluators  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--genomes", type=int, default=1000)
  p.add_argument("--batch", type=int, default=250)
  args = p.parse_args()
  robot = load_robot()
  ev = evaluators.Evaluator(robot, Config(), "distance_x")
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  finite, low, dist = [], [], []
  for start in range(0, args.genomes, args.batch):
    g = jax.random.uniform(jax.random.key(start), (1, args.batch, 32), minval=-1, maxval=1)
    t = ev.simulate(sc, g)
    finite.append(t.finite[0])
    low.append(t.min_height[0])
    dist.append(t.xy[0, :, -1, 0] - t.start_xy[0, :, 0])
  finite, low, dist = map(np.concatenate, (finite, low, dist))
  print(f"genomes {finite.size}: non-finite {int((~finite).sum())}, lowest point {low.min():.4f} m "
        f"(deepest penetration), distance along +X {dist.min():.2f} .. {dist.max():.2f} m")
  sys.exit(0 if finite.all() and low.min() > -0.03 else 1)


if __name__ == "__main__":
  main()
