"""Evolution of the intact gait on MJX: reproducible, improving, one rollout program compiled once."""

import jax
import numpy as np
import pytest

from mjx_recover.storage import checkpoint as ck
from mjx_recover.sim import damage as dmg
from mjx_recover.config import Config
from mjx_recover.evolution import evaluators
from mjx_recover.evolution import ga
from mjx_recover.evolution import evolve
from mjx_recover.evolution import starts
from mjx_recover.storage import programs
from mjx_recover.evolution.evolve import Interrupted


@pytest.fixture(scope="module")
def evolved(robot, tiny_cfg, intact_evaluator, compile_counter):
  """Three independent runs of the tiny configuration, with the programs built recorded
  (compiled, or loaded from JAX's persistent cache: both are counted).

  The program store is off here, so the session's rollout program is compiled directly
  and lands in the persistent cache, where tests/storage/test_programs.py's direct
  compilation of the same program finds it."""
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  with pytest.MonkeyPatch.context() as m:
    m.setattr(programs, "folder", lambda: None)
    first = len(compile_counter.names)
    res = evolve.evolve(intact_evaluator, sc, ga.run_keys(0, 1, 3, stream=0))
    second = len(compile_counter.names)
    again = evolve.evolve(intact_evaluator, sc, ga.run_keys(0, 1, 3, stream=0))
  names = compile_counter.names
  return sc, res, again, (names[first:second], names[second:])


@pytest.mark.slow
def test_one_program_simulates_every_batch_of_the_job(evolved, tiny_cfg, intact_evaluator):
  sc, res, again, (compiled_first, compiled_again) = evolved
  # 4 generations in chunks of 2, two experiments: the initial population (two pieces of a
  # generation's size), every generation's offspring and the final trajectories all call
  # one rollout program, compiled by the first experiment unless an earlier test of this
  # session had; the second compiles nothing.
  assert evolve.chunk_length(tiny_cfg.generations, tiny_cfg.chunk) == 2
  assert res.history.best.shape == (4, 1, 3)
  assert compiled_first.count("jit(_rollouts)") <= 1, compiled_first
  assert compiled_again == [], compiled_again
  traj = intact_evaluator.simulate(sc, np.asarray(res.states.population)[:, :, 0])  # a genome of each run
  assert traj.xy.shape[:2] == (1, 3)
  executables = [key[0] for key in intact_evaluator._executables]
  assert executables.count(intact_evaluator._simulate) == 1, executables
  # a generation's batch (conftest presets the session evaluator to the same size)
  assert intact_evaluator.block == 3 * (tiny_cfg.population - tiny_cfg.population // 2)


@pytest.mark.slow
def test_best_never_gets_worse_and_the_search_improves_on_the_initial_best(evolved):
  """Elitism: no run's best ever drops. Search: 4 generations of 4 offspring need not
  beat a run's initial best (on the converged physics 2 of these 3 runs do not), but
  some run must."""
  sc, res, _, _ = evolved
  initial_best = res.initial_fitness.max(axis=-1)  # (1, 3)
  best = res.history.best  # (4, 1, 3)
  assert np.all(np.diff(best, axis=0) >= 0)
  assert np.all(best[0] >= initial_best)
  assert np.any(best[-1] > initial_best), (initial_best, best[-1])


@pytest.mark.slow
def test_runs_are_independent(evolved):
  sc, res, _, _ = evolved
  pop = np.asarray(res.states.population)[0]
  assert not np.array_equal(pop[0], pop[1]) and not np.array_equal(pop[1], pop[2])


@pytest.mark.slow
def test_same_seed_is_bit_identical(evolved, intact_evaluator):
  sc, res, again, _ = evolved
  np.testing.assert_array_equal(np.asarray(again.states.population), np.asarray(res.states.population))
  np.testing.assert_array_equal(np.asarray(again.states.fitness), np.asarray(res.states.fitness))
  other = evolve.evolve(intact_evaluator, sc, ga.run_keys(1, 1, 3, stream=0))
  assert not np.array_equal(np.asarray(other.states.population), np.asarray(res.states.population))


@pytest.mark.slow
def test_fitness_is_the_simulated_distance(evolved, intact_evaluator):
  """The GA's stored fitness equals a fresh simulation of the genome it belongs to."""
  sc, res, _, _ = evolved
  genomes, fitness = ga.best_of(res.states)
  traj = intact_evaluator.simulate(sc, genomes)  # (1, 3) runs
  np.testing.assert_allclose(traj.xy[..., -1, 0] - traj.start_xy[..., 0], fitness, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("field,value,message", [
    ("population", 0, "population must be at least 2"),
    ("population", 1, "population must be at least 2"),
    ("generations", 0, "generations must be at least 1"),
    ("generations", -3, "generations must be at least 1"),
    ("episode_seconds", -1.0, "episode_seconds must be positive"),
])
def test_bad_config_is_refused(field, value, message):
  with pytest.raises(ValueError, match=message):
    Config(**{field: value})


def test_upright_term_charges_an_upside_down_sample_at_least_standing_still():
  """A hand-made trajectory: the robot keeps pace with the baseline but is upside down on
  its last two samples. Without the term (the paper's fitness) it matches the baseline
  exactly; with it, those two samples cost what a robot that never moved would."""
  import jax.numpy as jnp
  from mjx_recover.evolution import fitness as fit
  from mjx_recover.sim import episode
  from mjx_recover.sim.rollout import Trajectory
  baseline = jnp.stack([jnp.linspace(0.1, 1.0, 10), jnp.zeros(10)], -1)
  up = jnp.ones(10).at[-2:].set(-1.0)
  traj = Trajectory(xy=baseline + 5.0, start_xy=jnp.full(2, 5.0), touch=None, min_height=jnp.float32(0),
                    finite=jnp.bool_(True), up=up)
  assert float(fit.fitness("recovery", traj, baseline)) == pytest.approx(0.0, abs=1e-5)
  assert float(fit.fitness("recovery", traj, baseline, upright=True)) == pytest.approx(-(0.9 + 1.0), abs=1e-5)
  # a flipped sample that is already further off than standing still keeps its own cost
  far = traj._replace(xy=traj.xy.at[-1].add(jnp.array([0.0, 3.0])))
  assert float(fit.fitness("recovery", far, baseline, upright=True)) == pytest.approx(-(0.9 + 3.0), abs=1e-5)
  # For distance, the term counts the way until the first upside-down sample (the 9th, at 0.9 m)
  # less 100 m for turning over, the same in NumPy as in JAX; a gait that never turns over
  # keeps its whole distance, and one that crawls 0.1 m upright ranks above the one that flips.
  assert float(fit.fitness("distance_x", traj)) == pytest.approx(1.0, abs=1e-6)
  assert float(fit.fitness("distance_x", traj, upright=True)) == pytest.approx(0.9 - 100.0, abs=1e-4)
  as_numpy = Trajectory(*(None if a is None else np.asarray(a) for a in traj))
  assert float(as_numpy.upright_distance_x) == pytest.approx(0.9, abs=1e-6)
  assert float(episode.distance_x(as_numpy, upright=True)) == pytest.approx(0.9 - 100.0, abs=1e-4)
  assert float(fit.fitness("distance_x", traj._replace(up=jnp.ones(10)), upright=True)) == pytest.approx(1.0, abs=1e-6)
  crawl = traj._replace(xy=jnp.stack([jnp.linspace(5.01, 5.1, 10), jnp.full(10, 5.0)], -1), up=jnp.ones(10))
  assert float(fit.fitness("distance_x", crawl, upright=True)) > float(fit.fitness("distance_x", traj, upright=True))


@pytest.mark.slow
def test_several_starts_score_each_genome_by_its_mean_over_them(robot, tiny_cfg):
  """With ``starts`` 3 the GA's fitness of a genome is the mean of its distances from the
  damage's own start and two perturbed ones (a locked joint at its lock angle in each);
  the perturbed poses come from the seed."""
  cfg = tiny_cfg.replace(starts=3)
  damages = [dmg.INTACT, dmg.parse("locked:4:-20", robot)]
  poses = starts.start_poses(robot, cfg)
  np.testing.assert_array_equal(poses[0], robot.mj_model.qpos0)
  hinge = np.degrees(poses[1:, robot.joint_qpos] - robot.mj_model.qpos0[robot.joint_qpos])
  assert 0 < np.abs(hinge).max() <= cfg.start_noise_deg
  np.testing.assert_array_equal(starts.start_poses(robot, cfg.replace(seed=0)), poses)
  assert not np.array_equal(starts.start_poses(robot, cfg.replace(seed=1)), poses)
  sc = starts.start_scenarios(robot, cfg, damages)
  qpos = np.asarray(sc.data0.qpos)  # (2 damages x 3 starts, nq)
  np.testing.assert_allclose(qpos[:3, robot.joint_qpos], poses[:, robot.joint_qpos], atol=1e-6)
  np.testing.assert_allclose(qpos[3:, robot.joint_qpos[3]], np.radians(-20.0), atol=1e-6)
  genomes = np.asarray(jax.random.uniform(jax.random.key(3), (2, 1, 3, 32), minval=-1, maxval=1))
  with evaluators.PoolEvaluator(robot, cfg, "distance_x", processes=2) as ev:
    f = np.asarray(ev._fitness(sc, None, genomes))  # (2, 1, 3)
    each = np.stack([np.asarray(ev.pool.rollouts(jax.tree.map(lambda a: a[i:i + 1], sc),
                                                 genomes[i // 3][None]).displacement[0, ..., 0])
                     for i in range(6)])  # (6, 1, 3): every start of every damage on its own
  each = each.reshape(2, 3, 1, 3)
  assert np.abs(each[:, 1:] - each[:, :1]).max() > 1e-4  # the starts lead somewhere else
  np.testing.assert_allclose(f, each.mean(1), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_resampled_starts_score_every_genome_again_from_each_generations_poses(robot, tiny_cfg, tmp_path):
  """With ``resample_starts`` generation g draws its own perturbed starts (the damage's own
  start, and a locked joint's angle, stay) and scores survivors with offspring: after the
  last generation every genome's fitness is its mean from that generation's poses, also
  when interrupted and resumed. A restarted scenario, forward-computed, is the scenario
  built from that pose."""
  import mujoco
  from mjx_recover.sim import mujoco_backend as mb
  from mjx_recover.sim.damage import restarted
  cfg = tiny_cfg.replace(population=4, generations=2, chunk=1, starts=2, resample_starts=True)
  damages = [dmg.INTACT, dmg.parse("locked:4:-20", robot)]
  at = starts.generation_starts(robot, cfg, damages)
  sc = starts.start_scenarios(robot, cfg, damages)
  np.testing.assert_allclose(at(0).qpos, np.asarray(sc.data0.qpos), atol=1e-6)
  np.testing.assert_allclose(at(0).jnt_range, np.asarray(sc.fields["jnt_range"]), atol=1e-6)
  np.testing.assert_array_equal(at(1).qpos[::2], at(2).qpos[::2])  # each damage's own start
  assert np.abs(at(1).qpos[1::2] - at(2).qpos[1::2]).max() > 1e-3
  np.testing.assert_allclose(at(2).qpos[2:, robot.joint_qpos[3]], np.radians(-20.0), atol=1e-6)
  built = dmg.stack([dmg.scenario(robot, damages[i // 2], qpos=q) for i, q in enumerate(at(2).qpos)])
  # Forward-computed (in C MuJoCo: what MJX's in-program forward computes, to float32,
  # without compiling one), each restarted scenario is the one built from its pose.
  again = restarted(sc, at(2))
  for i in range(len(built.data0.qpos)):
    m = mb.scenario_model(robot.mj_model, jax.tree.map(lambda a: np.asarray(a)[i], again.fields))
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(again.data0.qpos)[i]
    mujoco.mj_forward(m, d)
    for name in ("qpos", "xpos", "sensordata"):
      np.testing.assert_allclose(getattr(d, name), np.asarray(getattr(built.data0, name))[i], atol=1e-5, err_msg=name)
  with evaluators.PoolEvaluator(robot, cfg, "distance_x", processes=2) as ev:
    res = evolve.evolve(ev, sc, ga.run_keys(0, 2, 1, stream=0), restarts=at)
    pop = np.asarray(res.states.population)  # (2, 1, 4, G)
    again = np.asarray(ev._fitness(built, None, pop))
    first = np.asarray(ev._fitness(sc, None, pop))
    # Interrupted after generation 1 and resumed: generation 2 draws the same starts.
    cks = ck.Checkpoints(tmp_path, "recovery", {"config": {"seed": 0}}, every=1)
    with pytest.raises(Interrupted):
      evolve.evolve(ev, sc, ga.run_keys(0, 2, 1, stream=0), restarts=at, checkpoints=cks,
                should_stop=iter([False, True]).__next__)  # polled before each chunk
    assert cks.steps() == [0, 1]
    resumed = evolve.evolve(ev, sc, ga.run_keys(0, 2, 1, stream=0), restarts=at, checkpoints=cks)
  np.testing.assert_allclose(np.asarray(res.states.fitness), again, rtol=1e-5, atol=1e-6)
  assert np.abs(again - first).max() > 1e-4  # generation 2's starts are not generation 0's
  assert res.env_steps == evolve.evolution_rollouts(cfg, 2, 1) * cfg.episode.physics_steps(robot.timestep)
  with pytest.raises(ValueError, match="restarts"):
    evolve.evolve(ev, sc, ga.run_keys(0, 2, 1, stream=0))
  assert resumed.resumed_from == 1
  for name in ("population", "fitness"):
    np.testing.assert_array_equal(np.asarray(getattr(resumed.states, name)), np.asarray(getattr(res.states, name)))


def test_lock_noise_seizes_each_perturbed_start_near_the_lock_angle(robot, tiny_cfg):
  """With ``lock_noise_deg`` the perturbed starts seize a locked joint within that many
  degrees of its angle (its range and its start pose both), the damage's own start at the
  angle itself, and resampled starts draw new angles; other faults are untouched."""
  cfg = tiny_cfg.replace(starts=3, lock_noise_deg=0.3, resample_starts=True)
  damages = [dmg.parse("locked:4:-20", robot), dmg.parse("lost:5", robot)]
  each = starts.start_damages(robot, cfg, damages)
  angles = [d.faults[0].value for d in each[:3]]
  assert angles[0] == -20.0 and all(0 < abs(a + 20.0) <= 0.3 for a in angles[1:]) and angles[1] != angles[2]
  assert each[3:] == [damages[1]] * 3
  sc = starts.start_scenarios(robot, cfg, damages)
  jid = robot.mj_model.joint(robot.spec.joints[3].name).id
  np.testing.assert_allclose(np.degrees(np.asarray(sc.fields["jnt_range"])[:3, jid].mean(-1)), angles, atol=1e-4)
  adr = robot.joint_qpos[3]
  np.testing.assert_allclose(np.degrees(np.asarray(sc.data0.qpos)[:3, adr]), angles, atol=1e-4)
  # Resampled: generation g draws its own offsets; the own start stays at the angle.
  again = starts.generation_starts(robot, cfg, damages)(5)
  drawn = [d.faults[0].value for d in starts.start_damages(robot, cfg, damages, 5)[:3]]
  assert drawn[0] == -20.0 and all(0 < abs(a + 20.0) <= 0.3 for a in drawn[1:]) and drawn[1:] != angles[1:]
  np.testing.assert_allclose(np.degrees(again.qpos[:3, adr]), drawn, atol=1e-4)
  np.testing.assert_allclose(np.degrees(again.jnt_range[:3, jid].mean(-1)), drawn, atol=1e-4)
  with pytest.raises(ValueError, match="starts of 2"):
    tiny_cfg.replace(lock_noise_deg=0.3)


def test_model_spread_scores_the_perturbed_starts_on_drawn_self_models(robot, tiny_cfg):
  """With ``model_spread`` start k >= 1 runs on the damaged model with a parameter error
  drawn as the plant's mismatch is (not the plant's own numbers), start 0 on the model
  itself; resampled, each generation draws new ones; a restart carries them, and C MuJoCo
  on its fields goes where the mismatched damaged model itself goes."""
  from mjx_recover.faults import mismatch as mm
  from mjx_recover.sim import mujoco_backend as mb
  from mjx_recover.sim.rollout import Layout
  cfg = tiny_cfg.replace(starts=3, model_spread=0.1, resample_starts=True)
  damage = dmg.parse("lost:5", robot)
  sc = starts.start_scenarios(robot, cfg, [damage])
  names = dmg.FIELDS + dmg.ERROR_FIELDS
  assert set(sc.fields) == set(names)
  nominal = dmg.scenario(robot, damage, fields=names)
  for k in range(3):
    error = None if k == 0 else mm.draw(robot, 0.1, cfg.seed, index=(k,))
    own = dmg.damaged_mj_model(robot, damage) if error is None else error.apply(dmg.damaged_mj_model(robot, damage))
    m = mb.scenario_model(robot.mj_model, jax.tree.map(lambda a: np.asarray(a)[k], sc.fields))
    for name in names:
      np.testing.assert_allclose(getattr(m, name), getattr(own, name), rtol=1e-6, atol=1e-9, err_msg=name)
  np.testing.assert_array_equal(np.asarray(sc.fields["geom_friction"])[0], nominal.fields["geom_friction"])
  friction = np.asarray(sc.fields["geom_friction"])[:, 0, 0] / nominal.fields["geom_friction"][0, 0]
  assert friction[0] == 1 and len(set(friction.round(6))) == 3  # two draws, each its own
  assert mm.draw(robot, 0.1, cfg.seed, index=(1,)).to_dict() != mm.draw(robot, 0.1, cfg.seed).to_dict()
  at = starts.generation_starts(robot, cfg, [damage])
  np.testing.assert_allclose(at(0).fields["body_mass"], np.asarray(sc.fields["body_mass"]), rtol=1e-6)
  later = at(4).fields
  np.testing.assert_array_equal(later["body_mass"][0], nominal.fields["body_mass"])  # the own start stays
  assert np.abs(later["body_mass"][1:] - np.asarray(sc.fields["body_mass"])[1:]).max() > 1e-4
  again = dmg.restarted(sc, at(4))
  error = mm.draw(robot, 0.1, cfg.seed, index=(2, 4))
  q0 = at(4).qpos[2]
  direct = mb.rollout(error.apply(dmg.damaged_mj_model(robot, damage)), np.full(32, 0.5), layout=Layout.of(robot),
                      controller=cfg.controller, episode=cfg.episode, touch_mask=dmg.touch_mask(robot, damage),
                      qpos=q0)
  with evaluators.PoolEvaluator(robot, cfg, "distance_x", processes=2) as ev:
    pooled = ev.simulate(jax.tree.map(lambda a: np.asarray(a)[2:], again), np.full((1, 1, 32), 0.5, np.float32))
  np.testing.assert_allclose(pooled.displacement[0, 0], direct.displacement, atol=1e-3)
  with pytest.raises(ValueError, match="starts of 2"):
    tiny_cfg.replace(model_spread=0.1)


@pytest.mark.slow
def test_diverging_rollouts_rank_last_and_are_counted(robot, tiny_cfg, intact_evaluator):
  """NaN mutations (sigma = NaN) poison ~80% of the offspring: evolution goes on."""
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  params = tiny_cfg.ga_params._replace(mutation_sigma=float("nan"))
  results = {"mjx": evolve.evolve(intact_evaluator, sc, ga.run_keys(0, 1, 3, stream=0), params=params)}
  with evaluators.PoolEvaluator(robot, tiny_cfg, "distance_x", processes=2) as pool_ev:
    results["mujoco"] = evolve.evolve(pool_ev, sc, ga.run_keys(0, 1, 3, stream=0), params=params)
  offspring = tiny_cfg.ga.offspring * 3
  for name, res in results.items():
    diverged = res.history.diverged.sum(axis=(1, 2))  # per generation, over the 3 runs
    assert np.all(diverged > 0) and np.all(diverged < offspring), (name, diverged)
    fitness = np.asarray(res.states.fitness)
    assert np.all(np.isfinite(res.history.best)), name
    assert np.all(np.diff(res.history.best, axis=0) >= 0), name
    genomes, best = ga.best_of(res.states)
    assert np.all(np.isfinite(genomes)) and np.all(np.isfinite(best)), name
    assert np.isneginf(fitness).any(), name  # the poisoned ones are kept only as -inf
