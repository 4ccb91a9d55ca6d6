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

from mjx_recover.config import Config  # noqa: E402
from mjx_recover.sim import mujoco_backend as mb  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402
from mjx_recover.sim.rollout import Layout  # noqa: E402

# name -> (model options, config changes). "converged" runs the solver to convergence:
# the reference every variant is compared with. "qpos0_hinge" is not an option: it
# starts the first hinge that many radians off, the noise floor of a chaotic gait (how
# far a change of a micro-radian alone moves the scores).
VARIANTS = {"baseline": ({}, {}),
            "start_1urad_off": ({"qpos0_hinge": 1e-6}, {}),
            "converged_100it_50ls": ({"iterations": 100, "ls_iterations": 50, "tolerance": 1e-12,
                                      "ls_tolerance": 1e-6}, {}),
            "newton_4it_4ls": ({"ls_iterations": 4}, {}),
            "newton_4it_2ls": ({"ls_iterations": 2}, {}),
            "newton_2it_8ls": ({"iterations": 2}, {}),
            "newton_2it_4ls": ({"iterations": 2, "ls_iterations": 4}, {}),
            "newton_1it_4ls": ({"iterations": 1, "ls_iterations": 4}, {}),
            "no_eulerdamp": ({"disableflags": mujoco.mjtDisableBit.mjDSBL_EULERDAMP}, {}),
            "dt_20ms": ({"timestep": 0.02}, {"control_substeps": 1})}
REFERENCE = "converged_100it_50ls"
HORIZONS = (2.0, 10.0)  # seconds: before and after the gait's chaos takes over


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--genomes", type=int, default=64)
  args = p.parse_args()
  genomes = np.random.default_rng(0).uniform(-1, 1, (args.genomes, 32))
  out = {}
  for name, (options, changes) in VARIANTS.items():
    robot = load_robot()
    m = robot.mj_model
    for k, v in options.items():
      if k == "qpos0_hinge":
        m.qpos0[7] += v
      elif k == "disableflags":
        m.opt.disableflags |= v
      else:
        setattr(m.opt, k, v)
    cfg = Config(**changes)
    finite, low, dist = [], [], []
    for seconds in HORIZONS:
      episode = cfg.replace(episode_seconds=seconds).episode
      trajs = [mb.rollout(m, g, layout=Layout.of(robot), controller=cfg.controller, episode=episode)
               for g in genomes]
      dist.append(np.array([t.displacement[0] for t in trajs]))
      finite.append(np.array([t.finite for t in trajs]))
      low.append(min(float(t.min_height) for t in trajs))
    out[name] = (dist, finite[-1], low[-1])
  base = out[REFERENCE][0]
  print("| variant | finite | deepest point (cm) | " + " | ".join(
      f"median abs difference of the {s:g} s distance from converged (m) | rank correlation at {s:g} s" for s in HORIZONS) + " |")
  print("| --- | --- | --- |" + " --- | --- |" * len(HORIZONS))
  for name, (dist, finite, low) in out.items():
    cells = []
    for d, b in zip(dist, base):
      rank = np.corrcoef(np.argsort(np.argsort(d)), np.argsort(np.argsort(b)))[0, 1]
      cells.append(f"{np.median(np.abs(d - b)):.4f} | {rank:.2f}")
    print(f"| {name} | {finite.mean():.2f} | {100 * low:.2f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
  main()
