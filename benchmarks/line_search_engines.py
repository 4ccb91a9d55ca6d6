"""MJX and C MuJoCo with the line search capped at 8 and at 4 iterations, open loop.

    python benchmarks/line_search_engines.py

One fixed random control sequence (the one tests/sim/test_robot.py uses) over 2 s on the
intact robot; prints the largest torso-position difference between pairs of (engine,
cap) and the first step where the two caps of one engine part by more than 0.1 mm.
"""

import pathlib
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mjx_recover.sim import damage as dmg  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402

STEPS = 200  # 2 s at 10 ms


def controls(nu: int) -> np.ndarray:
  return np.repeat(np.random.default_rng(3).uniform(-0.8, 0.8, (STEPS // 10, nu)), 10, axis=0)


def c_mujoco(ls: int) -> np.ndarray:
  m = load_robot().mj_model
  m.opt.ls_iterations = ls
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  out = []
  for c in controls(m.nu):
    d.ctrl[:] = c
    mujoco.mj_step(m, d)
    out.append(d.qpos.copy())
  return np.array(out)


def mjx_(ls: int) -> np.ndarray:
  robot = load_robot()
  robot.mj_model.opt.ls_iterations = ls
  mx = mjx.put_model(robot.mj_model)

  def step(dx, c):
    dx = mjx.step(mx, dx.replace(ctrl=c))
    return dx, dx.qpos

  d0 = dmg.scenario(robot, dmg.INTACT).data0
  ctrl = jnp.asarray(controls(robot.mj_model.nu), jnp.float32)
  return np.asarray(jax.jit(lambda dx, c: jax.lax.scan(step, dx, c))(d0, ctrl)[1])


def main():
  runs = {"C 8": c_mujoco(8), "C 4": c_mujoco(4), "MJX 8": mjx_(8), "MJX 4": mjx_(4)}
  torso = {k: v[:, :3] for k, v in runs.items()}
  for a, b in [("MJX 8", "C 8"), ("MJX 4", "C 8"), ("MJX 4", "MJX 8"), ("C 4", "C 8"), ("MJX 4", "C 4")]:
    print(f"{a} vs {b}: {np.abs(torso[a] - torso[b]).max():.2e} m")
  for engine in ("C", "MJX"):
    apart = np.abs(torso[f"{engine} 4"] - torso[f"{engine} 8"]).max(axis=1) > 1e-4
    print(f"{engine}: caps 4 and 8 part at step {int(np.argmax(apart)) if apart.any() else 'never'}")


if __name__ == "__main__":
  main()
