"""MJX's Warp implementation (``--backend mjx-warp``) against C MuJoCo.

Warp's CPU backend (the full ``warp-lang`` wheel, in the test extra) runs the small
checks on any machine; the 1,000-genome check and the recovery program need a CUDA GPU
and skip elsewhere.
On a GPU: ``python -m pytest tests/sim/test_warp.py`` (benchmarks/RESULTS.md has its output).
The tolerances are the JAX implementation's (tests/sim/test_robot.py, tests/sim/test_damage.py).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import c_open_loop
from mujoco import mjx

from mjx_recover.sim import damage as dmg
from mjx_recover.experiments import recovery
from mjx_recover.experiments.intact import Intact
from mjx_recover.evolution import evaluators as ev
from mjx_recover.sim import mujoco_backend as mb
from mjx_recover.sim import rollout as ro
from mjx_recover.sim.backends import warp_available

pytestmark = pytest.mark.skipif(not warp_available(), reason="NVIDIA Warp is not installed "
                                "(pip install -e '.[test]' brings its CPU build)")
TORSO_TOL_M, JOINT_TOL_RAD, AMPUTATION_TOL_M = 1e-4, 1e-3, 1e-3


def _gpu() -> bool:
  return jax.default_backend() == "gpu"


def _open_loop(robot, damages, ctrl):
  """(len(damages), T, nq) qpos of Warp open-loop episodes, one world per damage."""
  mx = ro.put_model(robot.mj_model, "warp")
  layout = ro.Layout.of(robot)
  sc = dmg.stack([dmg.scenario(robot, d) for d in damages])
  start = {k: getattr(sc.data0, k) for k in ro.START_FIELDS}

  def episode(fields, start):
    m = dmg.apply(mx, fields)
    template = ro.warp_template(robot.mj_model, layout, len(damages))

    def step(d, c):
      d = mjx.step(m, d.replace(ctrl=c))
      return d, d.qpos

    return jax.lax.scan(step, ro.start_data(m, start, template), jnp.asarray(ctrl, jnp.float32))[1]

  return np.asarray(jax.jit(jax.vmap(episode))(sc.fields, start))



@pytest.mark.slow
def test_warp_matches_c_mujoco_open_loop_and_amputations(robot):
  """2 s open loop on the intact body (the JAX check's controls), and 1 s on all 8
  amputated bodies against MjSpec amputations, each world in one vmapped Warp program;
  the C reference runs the MJCF as it is (one physics: no engine changes its solver)."""
  m = robot.mj_model
  rng = np.random.default_rng(3)
  ctrl = np.repeat(rng.uniform(-0.8, 0.8, (20, m.nu)), 10, axis=0)  # 2 s at 10 ms
  ref = c_open_loop(m, ctrl)
  damages = [dmg.INTACT] + [dmg.parse(str(j.number), robot) for j in robot.spec.joints]
  q = _open_loop(robot, damages, ctrl)
  assert np.abs(q[0, :, :3] - ref[:, :3]).max() < TORSO_TOL_M
  assert np.abs(q[0][:, robot.joint_qpos] - ref[:, robot.joint_qpos]).max() < JOINT_TOL_RAD
  assert np.abs(ref[-1, :2] - ref[0, :2]).max() > 100 * TORSO_TOL_M  # it moved
  for i, damage in enumerate(damages[1:], start=1):
    amputated = dmg.amputated_open_loop(robot, damage, ctrl[:100])
    err = np.abs(q[i, :100, :3] - amputated[:, :3]).max()
    assert err < AMPUTATION_TOL_M, (damage.name, err)
    # Not vacuous: the amputated body ends away from the intact one.
    assert np.abs(amputated[-1, :3] - q[0, 99, :3]).max() > 10 * AMPUTATION_TOL_M, damage.name


@pytest.mark.slow
def test_three_backends_hold_together_in_closed_loop(robot, tiny_cfg, intact_evaluator):
  """One physics: the same 2 scenarios x 3 genomes through MJX-Warp, MJX-JAX and C MuJoCo
  over 1 s of closed loop, each rollout on its own damaged body (a Warp world given another
  scenario's model is 0.1 m off; the MJCF's old 4-iteration solve put Warp 0.4 m off C).
  MJX-JAX is the session's evaluator, one scenario a call: the (1, 12) program that
  tests/evolution and tests/storage simulate, so no program is compiled for it here."""
  damages = [dmg.INTACT, dmg.parse("lost:6", robot)]
  sc = dmg.stack([dmg.scenario(robot, d) for d in damages])
  g = np.asarray(jax.random.uniform(jax.random.key(1), (2, 3, 32), minval=-1, maxval=1))
  warp = ev.make_evaluator(robot, tiny_cfg.replace(backend="mjx-warp"), "distance_x")
  assert warp.backend == "mjx-warp" and intact_evaluator.backend == "mjx" and intact_evaluator.impl == "jax"
  each = [intact_evaluator.simulate(dmg.stack([dmg.scenario(robot, d)]), g[i:i + 1]) for i, d in enumerate(damages)]
  xy = {"warp": warp.simulate(sc, g), "jax": jax.tree.map(lambda *a: np.concatenate(a), *each)}
  layout = ro.Layout.of(robot)
  c = np.array([[mb.rollout(dmg.damaged_mj_model(robot, d), g[i, j], layout=layout, controller=tiny_cfg.controller,
                            episode=tiny_cfg.episode, touch_mask=dmg.touch_mask(robot, d)).xy
                 for j in range(3)] for i, d in enumerate(damages)])
  assert all(t.finite.all() for t in xy.values())
  # 1 s (sample 50 of 100 over 2 s): before the touch reflex's chaos has grown.
  runs = {"c": c[:, :, :50], **{k: np.asarray(t.xy)[:, :, :50] for k, t in xy.items()}}
  for a, b in (("warp", "c"), ("jax", "c"), ("warp", "jax")):
    err = np.linalg.norm(runs[a] - runs[b], axis=-1).max(axis=-1)  # (2, 3) worst over the second
    assert np.median(err) < 1e-3 and err.max() < 1e-2, (a, b, err)
  # Not vacuous: the rollouts move, and the two bodies move differently.
  assert np.abs(c[:, :, 49] - c[:, :, 0]).max() > 0.05
  assert np.abs(c[0, :, 49] - c[1, :, 49]).max() > 0.01


@pytest.mark.slow
def test_warp_runs_each_start_on_its_own_drawn_self_model(robot, tiny_cfg):
  """``--model-spread``: the perturbed starts' self-models (friction, damping, masses and
  gains drawn off the model's) are per-world fields in the Warp program too: over 1 s each
  rollout follows C MuJoCo on its own drawn model, and not the model itself."""
  from mjx_recover.evolution import starts
  cfg = tiny_cfg.replace(backend="mjx-warp", starts=3, model_spread=0.2)
  damage = dmg.parse("lost:6", robot)
  sc = starts.start_scenarios(robot, cfg, [damage])
  g = np.asarray(jax.random.uniform(jax.random.key(1), (3, 2, 32), minval=-1, maxval=1))
  xy = np.asarray(ev.make_evaluator(robot, cfg, "distance_x").simulate(sc, g).xy)[:, :, :50]
  layout, qpos = ro.Layout.of(robot), np.asarray(sc.data0.qpos)

  def c(i, model):
    return [mb.rollout(model, g[i, j], layout=layout, controller=cfg.controller, episode=cfg.episode,
                       touch_mask=dmg.touch_mask(robot, damage), qpos=qpos[i]).xy[:50] for j in range(2)]

  own = np.array([c(i, mb.scenario_model(robot.mj_model, {k: np.asarray(v)[i] for k, v in sc.fields.items()}))
                  for i in range(3)])
  nominal = np.array([c(i, dmg.damaged_mj_model(robot, damage)) for i in range(3)])
  assert np.linalg.norm(xy - own, axis=-1).max() < TORSO_TOL_M
  assert np.linalg.norm(xy[0] - nominal[0], axis=-1).max() < TORSO_TOL_M  # start 0: the model itself
  assert np.linalg.norm(xy[1:] - nominal[1:], axis=-1).max(-1).min() > 10 * TORSO_TOL_M


@pytest.mark.skipif(not _gpu(), reason="1,000 rollouts of 10 s need a CUDA GPU "
                    "(python -m pytest tests/sim/test_warp.py there)")
def test_warp_random_genomes_stay_finite_and_above_the_floor(robot):
  from mjx_recover.config import Config
  e = ev.Evaluator(robot, Config(), "distance_x", impl="warp")
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  g = jax.random.uniform(jax.random.key(0), (1, 1000, 32), minval=-1, maxval=1)
  traj = e.simulate(sc, g)
  assert traj.finite.all()
  assert traj.min_height.min() > -0.03  # the JAX check's bound (the lower legs are 4 cm thick)


@pytest.mark.skipif(not _gpu(), reason="the MJX-Warp recovery program runs on a CUDA GPU (Warp's CPU build "
                    "compiles and steps it for minutes; the CPU default is C MuJoCo)")
def test_recovery_through_mjx_warp(robot, tiny_cfg, intact_evaluator):
  """The GPU default path (MJX-Warp recovery): two amputations x 2 runs in one rollout
  program, 4 genomes x 2 generations.

  On a CPU the physics of this backend is held to C MuJoCo by the tests above (open loop,
  amputations, the closed loop), and the evolution loop by tests/evolution/test_evolve.py
  on MJX-JAX; the program itself is tested where it runs (``benchmarks/gpu_warp.sh test``).
  """
  cfg = tiny_cfg.replace(backend="mjx-warp", population=4, generations=2)
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  genome = np.asarray(jax.random.uniform(jax.random.key(5), (32,), minval=-1, maxval=1))
  # On the session evaluator's rollout program (one scenario, 12 genomes: tests/evolution), one program fewer
  traj = jax.tree.map(lambda a: a[0, 0], intact_evaluator.simulate(sc, np.broadcast_to(genome, (1, 3, 32))))
  intact = Intact(genome, traj.relative_xy, float(traj.displacement[0]), traj.touch)
  damages = [dmg.parse("2", robot), dmg.parse("7", robot)]
  rec = recovery.recover(robot, cfg, intact, damages)
  assert rec.genomes.shape == (2, 2, 32) and rec.error.shape == (2, 2)
  best = rec.evolve.history.best  # (generations, scenarios, runs), fitness = -error
  assert np.all(np.diff(best, axis=0) >= 0)
  # The reported error is the re-simulated recovered trajectory's distance to the baseline.
  again = np.sum(np.linalg.norm(rec.recovered.relative_xy - intact.baseline_xy, axis=-1), axis=-1)
  np.testing.assert_allclose(again, rec.error, rtol=1e-6)
  # ... and close to the GA's own evaluation of that genome (another batch shape on
  # XLA:CPU: last bits differ, and the chaotic gait can amplify them to a few per cent).
  rel = np.abs(-best[-1] - rec.error) / rec.error
  assert np.median(rel) < 1e-3 and rel.max() < 0.1, rel
  rows = recovery.table2_rows(robot, rec, intact)
  assert [r["joint"] for r in rows] == [2, 7]
  assert rows[0]["mean_distance_x"] == pytest.approx(float(np.mean(rec.distance_x[0])))
