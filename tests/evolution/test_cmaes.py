"""CMA-ES: it learns the shape of a problem, not only its direction; its recovery driver
stops, resumes and seeds as the GA's does."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_recover.evolution import cmaes


def test_cmaes_finds_the_optimum_of_a_rotated_ill_conditioned_quadratic():
  """A rotated ellipsoid (axis scales 1 to 1e3, optimum inside the genome range) in 8
  dimensions: CMA-ES reaches it to 1e-6 in fitness within 400 generations of 10 (about
  4,000 evaluations, as Hansen's tutorial reports for this problem), which needs the
  covariance to match the ellipsoid (its condition number is checked to exceed 1e3); one run per scenario, two runs that differ by their keys."""
  n = 8
  rng = np.random.default_rng(0)
  rotation, _ = np.linalg.qr(rng.normal(size=(n, n)))
  scales = 10.0 ** np.linspace(0, 3, n)
  optimum = rng.uniform(-0.5, 0.5, n)

  def fitness(x):  # (S, R, lam, n) -> (S, R, lam), maximised
    y = (np.asarray(x) - optimum) @ rotation
    return -np.sum((scales * y) ** 2, axis=-1)

  p = cmaes.CMAParams(n=n, lam=10, low=-1.0, high=1.0, sigma0=0.3)
  keys = jax.vmap(lambda s: jax.vmap(lambda r: jax.random.fold_in(jax.random.key(s), r))(jnp.arange(2)))(jnp.arange(1))
  states, history = cmaes.search(fitness, keys, p, generations=400)
  assert history.shape == (400, 1, 2)
  assert np.all(np.diff(history, axis=0) >= 0)  # the best so far never gets worse
  assert np.all(history[-1] > -1e-6), history[-1]
  np.testing.assert_allclose(np.asarray(states.best)[0], np.stack([optimum] * 2), atol=1e-3)
  assert np.all(np.linalg.cond(np.asarray(states.cov)[0]) > 1e3)
  assert not np.array_equal(np.asarray(states.best)[0, 0], np.asarray(states.best)[0, 1])


def test_cmaes_samples_stay_in_the_genome_range():
  p = cmaes.CMAParams(n=4, lam=64, low=-1.0, high=1.0, sigma0=5.0)
  state = cmaes.init(jax.random.key(0), p)
  x, _ = cmaes.ask(state, p)
  assert x.shape == (64, 4) and float(jnp.min(x)) == -1.0 and float(jnp.max(x)) == 1.0


class _Bowl:
  """An evaluator whose rollout is a quadratic bowl with its top at 0.3 in every gene:
  :func:`search.evolve_cmaes`'s driver without physics."""

  replicated, kind, physics_steps = None, "distance_x", 1

  def __init__(self, cfg, backend):
    self.cfg, self.backend, self.compile_s = cfg, backend, 0.0

  jit = staticmethod(lambda fn, small=False, **options: jax.jit(fn, **options))

  def place(self, tree):
    return tree

  def prepare_rollouts(self, scenarios, per_scenario):
    pass

  def _fitness(self, scenarios, baseline, x):
    return -np.sum((np.asarray(x) - 0.3) ** 2, axis=-1)


def _bowl_cmaes(backend, tmp_path=None, stop_after=None, means=None, **changes):
  from mjx_recover.config import Config
  from mjx_recover.evolution import search
  from mjx_recover.evolution.ga import run_keys
  from mjx_recover.storage import checkpoint as ck
  cfg = Config(population=8, generations=6, chunk=2, recovery_method="cmaes", **changes)
  checks = None if tmp_path is None else ck.Checkpoints(tmp_path, "recovery", {"what": "bowl"}, every=2)
  calls = []

  def should_stop():
    calls.append(1)
    return stop_after is not None and len(calls) > stop_after

  try:
    return search.evolve_cmaes(_Bowl(cfg, backend), jnp.zeros((2,)), run_keys(0, 2, 3, stream=1), means=means,
                               checkpoints=checks, should_stop=should_stop)
  finally:
    if checks is not None:
      checks.close()


def test_cmaes_recovery_stopped_and_resumed_equals_one_uninterrupted(tmp_path):
  """The paper's evaluations at population 8 x 6 generations: 8 CMA-ES generations of 4
  (S=2 damages x R=3 runs). Stopped after 2 chunks (a checkpoint at generation 4) and
  resumed, it ends bit for bit where one uninterrupted search ends."""
  from mjx_recover.evolution.evolve import Interrupted
  whole = _bowl_cmaes("mujoco")
  assert whole.history.best.shape == (8, 2, 3) and whole.env_steps == 8 * 2 * 3 * 4
  assert np.all(np.diff(whole.history.best, axis=0) >= 0)
  with pytest.raises(Interrupted) as stopped:
    _bowl_cmaes("mujoco", tmp_path, stop_after=2)
  assert stopped.value.generation == 4
  resumed = _bowl_cmaes("mujoco", tmp_path)
  assert resumed.resumed_from == 4
  np.testing.assert_array_equal(resumed.history.best, whole.history.best)
  np.testing.assert_array_equal(np.asarray(resumed.states.population), np.asarray(whole.states.population))
  assert resumed.env_steps == whole.env_steps


def test_cmaes_recovery_starts_at_the_seeded_means():
  """Seeded at the bowl's top, every run's first samples lie within a few sigma0 of it;
  unseeded (uniform means), their best is farther away."""
  seeded = _bowl_cmaes("mujoco", means=np.full((2, 3, 32), 0.3, np.float32))
  unseeded = _bowl_cmaes("mujoco")
  first, first_unseeded = seeded.initial_fitness[..., 0], unseeded.initial_fitness[..., 0]
  assert np.all(first > first_unseeded), (first, first_unseeded)


def test_each_run_keeps_the_best_of_its_tries():
  p = cmaes.CMAParams(n=3, lam=4, low=-1.0, high=1.0, sigma0=0.3)
  keys = jax.random.split(jax.random.key(0), 2 * 6).reshape(2, 6)
  states = jax.vmap(jax.vmap(lambda k: cmaes.init(k, p)))(keys)
  fitness = jnp.array([[1.0, 5.0, 2.0, 0.0, -1.0, -3.0], [7.0, 8.0, 9.0, 4.0, 6.0, 5.0]])
  best = cmaes.best_tries(states._replace(best_fitness=fitness), tries=3)
  np.testing.assert_array_equal(np.asarray(best.best_fitness), [[5.0, 0.0], [9.0, 6.0]])
  np.testing.assert_array_equal(np.asarray(best.mean), np.asarray(states.mean)[[[0], [1]], [[1, 3], [2, 4]]])
  assert jax.random.key_data(best.key).shape == (2, 2) + jax.random.key_data(keys).shape[2:]


@pytest.mark.parametrize("stop_after", [1, 3])
def test_cmaes_restarts_stopped_at_a_try_boundary_or_after_the_tries_resume_bit_for_bit(tmp_path, stop_after):
  """Two tries of 2 generations, then the better one continued for the 4 left (8 in all).
  Stopped at generation 2 (where try 1 starts fresh) or 6 (continuing the best try), the
  resumed search ends where one uninterrupted ends; it is another search than one try's,
  and its best so far never drops although try 1 starts from scratch."""
  from mjx_recover.evolution.evolve import Interrupted
  tries = {"cmaes_restarts": 1, "cmaes_restart_generations": 2}
  whole = _bowl_cmaes("mujoco", **tries)
  assert np.all(np.diff(whole.history.best, axis=0) >= 0)
  assert not np.array_equal(whole.history.best, _bowl_cmaes("mujoco").history.best)
  with pytest.raises(Interrupted):
    _bowl_cmaes("mujoco", tmp_path, stop_after=stop_after, **tries)
  resumed = _bowl_cmaes("mujoco", tmp_path, **tries)
  assert resumed.resumed_from == 2 * stop_after
  np.testing.assert_array_equal(resumed.history.best, whole.history.best)
  np.testing.assert_array_equal(np.asarray(resumed.states.population), np.asarray(whole.states.population))
