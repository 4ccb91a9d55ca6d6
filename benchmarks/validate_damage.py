"""All 8 amputations: batched MJX lost segments vs MjSpec-amputated models in C MuJoCo.

    python benchmarks/validate_damage.py [--seeds 3]

Prints the largest torso position error at 1, 2 and 3 s per joint and control seed,
and how far the intact body ends from the amputated one (what the error is small against).
"""

import argparse
import sys
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mjx_recover.sim import damage as dmg  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402

STEPS = 300


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--seeds", type=int, default=3)
  args = p.parse_args()
  robot = load_robot()
  damages = [dmg.parse(str(j.number), robot) for j in robot.spec.joints] + [dmg.INTACT]
  sc = dmg.stack([dmg.scenario(robot, d) for d in damages])
  base = mjx.put_model(robot.mj_model)

  def episode(s, ctrl):
    m = dmg.apply(base, s.fields)

    def step(d, c):
      d = mjx.step(m, d.replace(ctrl=c))
      return d, d.qpos[:3]

    return jax.lax.scan(step, s.data0, ctrl)[1]

  run = jax.jit(jax.vmap(episode, in_axes=(0, None)))
  print("joint seed  err@1s     err@2s     err@3s     |intact-amputated|@3s")
  for seed in range(args.seeds):
    rng = np.random.default_rng(seed)
    ctrl = np.repeat(rng.uniform(-0.8, 0.8, (STEPS // 10, robot.mj_model.nu)), 10, axis=0)
    q = np.asarray(run(sc, jnp.asarray(ctrl, jnp.float32)))
    for i, d in enumerate(damages[:-1]):
      ref = dmg.amputated_open_loop(robot, d, ctrl)[:, :3]
      err = np.abs(q[i] - ref).max(axis=1)
      gap = np.abs(q[-1, -1] - ref[-1]).max()
      print(f"{d.faults[0].joint:5d} {seed:4d}  {err[99]:.2e}   {err[199]:.2e}   {err[299]:.2e}   {gap:.3f} m")


if __name__ == "__main__":
  main()
