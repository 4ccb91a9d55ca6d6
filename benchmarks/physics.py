"""One physics: where the engines' Newton solvers converge, and what converging costs.

    python benchmarks/physics.py                    # convergence table + C and MJX-JAX cost (CPU)
    python benchmarks/physics.py --cost-impls warp  # on a GPU: MJX-Warp's cost too

Convergence (open loop, tests/sim/test_robot.py's controls, 2 s): for each (iterations,
line-search iterations), C MuJoCo's iterations per step (mean, max), its torso distance
from a converged C solve (50 / 50, tolerance 1e-10), and each MJX implementation's
largest torso and joint difference from C MuJoCo at the same setting.

Cost (closed loop, random genomes, 10 s episodes): time per physics step at the MJCF's
setting over the time at the old 4 / 8 setting, measured in this process, alternated
(A B A B), best of each: C MuJoCo one episode after another on one core, MJX at a batch.
"""

import argparse
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from benchmarks.bench import time_rollouts  # noqa: E402
from benchmarks.warp_levers import variant  # noqa: E402
from mjx_recover.config import Config  # noqa: E402
from mjx_recover.sim import damage as dmg  # noqa: E402
from mjx_recover.sim import mujoco_backend as mb  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402

SETTINGS = [(4, 8), (6, 12), (8, 8), (8, 16), (10, 20)]
OLD = (4, 8)  # the MJCF's setting before one physics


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


def convergence(robot, impls, settings=SETTINGS):
  rng = np.random.default_rng(3)
  ctrl = np.repeat(rng.uniform(-0.8, 0.8, (20, robot.mj_model.nu)), 10, axis=0)
  converged_tol = variant(robot, 50, 50).mj_model
  converged_tol.opt.tolerance = 1e-10
  converged, _ = c_episode(converged_tol, ctrl)
  heads = " | ".join(f"MJX-{i.upper()} vs C, torso (m) / joints (rad)" for i in impls)
  print(f"| iterations / ls | C iterations per step (mean / max) | C vs converged C, torso (m) | {heads} |")
  print("| --- | --- | --- |" + " --- |" * len(impls))
  for it, ls in settings:
    m = variant(robot, it, ls).mj_model
    ref, nit = c_episode(m, ctrl)
    cells = []
    for impl in impls:
      q = mjx_episode(m, impl, ctrl)
      cells.append(f"{np.abs(q[:, :3] - ref[:, :3]).max():.1e} / {np.abs(q[:, 7:] - ref[:, 7:]).max():.1e}")
    print(f"| {it} / {ls} | {nit.mean():.2f} / {nit.max()} | {np.abs(ref[:, :3] - converged[:, :3]).max():.1e} "
          f"| {' | '.join(cells)} |", flush=True)


def c_cost(robot, cfg, genomes):
  """Seconds per physics step of C MuJoCo, one episode after another."""
  from mjx_recover.sim.rollout import Layout
  layout, data = Layout.of(robot), mujoco.MjData(robot.mj_model)
  t = time.perf_counter()
  for g in genomes:
    mb.rollout(robot.mj_model, g, layout=layout, controller=cfg.controller, episode=cfg.episode, data=data)
  return (time.perf_counter() - t) / (len(genomes) * cfg.episode.physics_steps(robot.timestep))


def mjx_cost(robot, cfg, impl, batch):
  """(seconds per physics step of one batched episode, best of 2; compile s)."""
  from mjx_recover.evolution import evaluators
  ev = evaluators.Evaluator(robot, cfg, "distance_x", impl=impl)
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  compile_s, dt, _, _ = time_rollouts(jax.jit(ev._rollouts), sc, batch)
  return dt / ev.physics_steps, compile_s


def cost(robot, impls, batch, episodes):
  cfg = Config()
  new = (robot.mj_model.opt.iterations, robot.mj_model.opt.ls_iterations)
  variants = {OLD: variant(robot, *OLD), new: robot}
  genomes = np.asarray(jax.random.uniform(jax.random.key(0), (episodes, 32), minval=-1, maxval=1))
  print(f"\nCost of {new[0]} / {new[1]} over {OLD[0]} / {OLD[1]} (10 s closed loop; {jax.devices()[0]})")
  print("| engine | batch | ms per physics step, old | ms, new | new / old |\n| --- | --- | --- | --- | --- |")
  best = {OLD: [], new: []}
  for _ in range(2):
    for key in (OLD, new):
      best[key].append(c_cost(variants[key], cfg, genomes))
  o, n = min(best[OLD]), min(best[new])
  print(f"| C MuJoCo, 1 core | 1 | {1e3 * o:.4f} | {1e3 * n:.4f} | {n / o:.2f} |", flush=True)
  for impl in impls:
    (o, _), (n, _) = mjx_cost(variants[OLD], cfg, impl, batch), mjx_cost(variants[new], cfg, impl, batch)
    print(f"| MJX-{impl.upper()} | {batch} | {1e3 * o:.3f} | {1e3 * n:.3f} | {n / o:.2f} |", flush=True)


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--impls", nargs="*", default=["jax", "warp"], help="MJX implementations in the convergence table")
  p.add_argument("--cost-impls", nargs="*", default=["jax"], help="MJX implementations whose cost is measured")
  p.add_argument("--batch", type=int, default=64, help="MJX batch of the cost rows")
  p.add_argument("--episodes", type=int, default=8, help="C MuJoCo episodes per cost measurement")
  p.add_argument("--skip-convergence", action="store_true")
  p.add_argument("--settings", nargs="*", default=[f"{i}/{ls}" for i, ls in SETTINGS],
                 help="ITERATIONS/LS pairs of the convergence table")
  args = p.parse_args()
  robot = load_robot()
  if not args.skip_convergence:
    convergence(robot, args.impls, [tuple(int(x) for x in pair.split("/")) for pair in args.settings])
  cost(robot, args.cost_impls, args.batch, args.episodes)


if __name__ == "__main__":
  main()
