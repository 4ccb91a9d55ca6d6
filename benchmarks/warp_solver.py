"""Where the engines' Newton solvers converge: C MuJoCo, MJX-JAX and MJX-Warp at several
(iterations, line-search iterations), on tests/sim/test_robot.py's open-loop controls (2 s).

    python benchmarks/warp_solver.py      # needs warp-lang (its CPU build is enough)

For each setting: C MuJoCo's iterations per step (mean, max), its torso distance from a
converged C solve (50 / 50, tolerance 1e-10), and each MJX implementation's largest torso
and joint difference from C MuJoCo at the same setting.
"""

import pathlib
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mjx_recover.sim.robot import load_robot  # noqa: E402

SETTINGS = [(4, 8), (6, 12), (8, 8), (8, 16), (10, 20)]


def c_episode(m, ctrl):
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  q, nit = [], []
  for c in ctrl:
    d.ctrl[:] = c
    mujoco.mj_step(m, d)
    q.append(d.qpos.copy())
    nit.append(int(d.solver_niter[0]))
  return np.array(q), np.array(nit)


def mjx_episode(m, impl, ctrl):
  mx = mjx.put_model(m, impl=impl)
  extra = {"naconmax": 64, "njmax": 64} if impl == "warp" else {}
  dx = mjx.forward(mx, mjx.make_data(m, impl=impl, **extra))

  def step(d, c):
    d = mjx.step(mx, d.replace(ctrl=c))
    return d, d.qpos

  return np.asarray(jax.jit(lambda d, c: jax.lax.scan(step, d, c)[1])(dx, jnp.asarray(ctrl, jnp.float32)))


def main():
  robot = load_robot()
  rng = np.random.default_rng(3)
  ctrl = np.repeat(rng.uniform(-0.8, 0.8, (20, robot.mj_model.nu)), 10, axis=0)

  def model(iterations, ls, tolerance=None):
    m = mujoco.MjModel.from_xml_path(str(robot.xml_path))
    m.opt.iterations, m.opt.ls_iterations = iterations, ls
    if tolerance is not None:
      m.opt.tolerance = tolerance
    return m

  converged, _ = c_episode(model(50, 50, 1e-10), ctrl)
  print("| iterations / ls | C iterations per step (mean / max) | C vs converged C, torso (m) "
        "| MJX-JAX vs C, torso (m) / joints (rad) | MJX-Warp vs C, torso (m) / joints (rad) |")
  print("| --- | --- | --- | --- | --- |")
  for it, ls in SETTINGS:
    m = model(it, ls)
    ref, nit = c_episode(m, ctrl)
    cells = []
    for impl in ("jax", "warp"):
      q = mjx_episode(m, impl, ctrl)
      cells.append(f"{np.abs(q[:, :3] - ref[:, :3]).max():.1e} / {np.abs(q[:, 7:] - ref[:, 7:]).max():.1e}")
    print(f"| {it} / {ls} | {nit.mean():.2f} / {nit.max()} | {np.abs(ref[:, :3] - converged[:, :3]).max():.1e} "
          f"| {cells[0]} | {cells[1]} |", flush=True)


if __name__ == "__main__":
  main()
