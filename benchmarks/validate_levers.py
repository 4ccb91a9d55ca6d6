"""How much the speed levers change the physics, in C MuJoCo (the reference engine).

    python benchmarks/validate_levers.py [--genomes 64]

The same random genomes, closed loop, 10 s on the intact robot, under the package's
settings and under each lever: how many episodes stay finite, the deepest penetration,
and how far each genome's 10 s distance moves from its baseline value.
"""

import argparse
import pathlib
import sys

import mujoco
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from mjx_recover import experiment as ex  # noqa: E402
from mjx_recover import mujoco_backend as mb  # noqa: E402
from mjx_recover.robot import load_robot  # noqa: E402
from mjx_recover.rollout import Layout  # noqa: E402

VARIANTS = {"baseline": ({}, {}), "newton_2it_4ls": ({"iterations": 2, "ls_iterations": 4}, {}),
            "newton_1it_4ls": ({"iterations": 1, "ls_iterations": 4}, {}),
            "dt_20ms": ({"timestep": 0.02}, {"control_substeps": 1})}


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--genomes", type=int, default=64)
  args = p.parse_args()
  genomes = np.random.default_rng(0).uniform(-1, 1, (args.genomes, 32))
  out = {}
  for name, (options, changes) in VARIANTS.items():
    robot = load_robot()
    for k, v in options.items():
      setattr(robot.mj_model.opt, k, v)
    cfg = ex.Config(**changes)
    trajs = [mb.rollout(robot.mj_model, g, layout=Layout.of(robot), controller=cfg.controller,
                        episode=cfg.episode) for g in genomes]
    out[name] = (np.array([t.displacement[0] for t in trajs]), np.array([t.finite for t in trajs]),
                 min(float(t.min_height) for t in trajs))
  base = out["baseline"][0]
  print("| variant | finite | deepest point (cm) | median abs change of 10 s distance (m) | "
        "rank correlation with baseline |")
  print("| --- | --- | --- | --- | --- |")
  for name, (d, finite, low) in out.items():
    rank = np.corrcoef(np.argsort(np.argsort(d)), np.argsort(np.argsort(base)))[0, 1]
    print(f"| {name} | {finite.mean():.2f} | {100 * low:.2f} | {np.median(np.abs(d - base)):.3f} | {rank:.2f} |")


if __name__ == "__main__":
  main()
