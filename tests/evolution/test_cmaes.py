"""CMA-ES: it learns the shape of a problem, not only its direction."""

import jax
import jax.numpy as jnp
import numpy as np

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
