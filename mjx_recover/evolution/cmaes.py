"""CMA-ES (Hansen's covariance matrix adaptation evolution strategy) over the controller's
genomes, as pure jit-able functions on stacks of independent runs.

The strategy is the standard (mu/mu_w, lambda)-CMA-ES of Hansen's tutorial ("The CMA
Evolution Strategy: A Tutorial", 2016) with its default learning rates; fitness is
**maximised**, as everywhere in this package. Samples are clipped to the genome range
``[low, high]`` before they are scored, and the update uses the clipped samples
(boundary handling by repair), so the mean stays where genomes can be. One run's state
is a :class:`CMAState`; stacks of runs carry leading axes (S, R) through ``jax.vmap``.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np


class CMAParams(NamedTuple):
  """The static settings of one CMA-ES: dimension, offspring, ranges and rates."""

  n: int
  lam: int
  low: float
  high: float
  sigma0: float

  @property
  def mu(self) -> int:
    return self.lam // 2

  @property
  def weights(self) -> np.ndarray:
    w = math.log(self.mu + 0.5) - np.log(np.arange(1, self.mu + 1))
    return w / w.sum()

  @property
  def mueff(self) -> float:
    return float(1.0 / np.sum(self.weights ** 2))

  def rates(self) -> dict:
    n, mueff = self.n, self.mueff
    cs = (mueff + 2) / (n + mueff + 5)
    c1 = 2 / ((n + 1.3) ** 2 + mueff)
    return {"cc": (4 + mueff / n) / (n + 4 + 2 * mueff / n), "cs": cs, "c1": c1,
            "cmu": min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff)),
            "damps": 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (n + 1)) - 1) + cs,
            "chi_n": math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n * n))}


class CMAState(NamedTuple):
  """One run: the search distribution, its evolution paths, and the best genome seen."""

  mean: jax.Array  # (n,)
  sigma: jax.Array  # ()
  cov: jax.Array  # (n, n)
  path_c: jax.Array  # (n,)
  path_s: jax.Array  # (n,)
  generation: jax.Array  # () int32
  best: jax.Array  # (n,) the best genome scored so far
  best_fitness: jax.Array  # ()
  key: jax.Array


def init(key: jax.Array, p: CMAParams, mean: Optional[jax.Array] = None) -> CMAState:
  """A run whose mean is ``mean`` (n,), or uniform in the genome range (as the GA's
  initial genomes are)."""
  k_mean, k_next = jax.random.split(key)
  uniform = jax.random.uniform(k_mean, (p.n,), minval=p.low, maxval=p.high)
  mean = uniform if mean is None else jnp.asarray(mean, jnp.float32)
  return CMAState(mean=mean, sigma=jnp.float32(p.sigma0), cov=jnp.eye(p.n), path_c=jnp.zeros(p.n),
                  path_s=jnp.zeros(p.n), generation=jnp.int32(0), best=mean,
                  best_fitness=jnp.float32(-jnp.inf), key=k_next)


def _factor(cov: jax.Array) -> tuple[jax.Array, jax.Array]:
  """B (n, n) and D (n,) with cov = B diag(D^2) B^T."""
  vals, vecs = jnp.linalg.eigh((cov + cov.T) / 2)
  return vecs, jnp.sqrt(jnp.maximum(vals, 1e-20))


def ask(state: CMAState, p: CMAParams) -> tuple[jax.Array, CMAState]:
  """``lam`` genomes (lam, n) to score, clipped to the range; the state's key advanced."""
  k_z, k_next = jax.random.split(state.key)
  b, d = _factor(state.cov)
  z = jax.random.normal(k_z, (p.lam, p.n))
  x = state.mean + state.sigma * (z * d) @ b.T
  return jnp.clip(x, p.low, p.high), state._replace(key=k_next)


def tell(state: CMAState, x: jax.Array, fitness: jax.Array, p: CMAParams) -> CMAState:
  """The distribution updated from the scored genomes ``x`` (lam, n), ``fitness`` (lam,)."""
  r = p.rates()
  w = jnp.asarray(p.weights, jnp.float32)
  f = jnp.where(jnp.isfinite(fitness), fitness, -jnp.inf)
  order = jnp.argsort(-f)[:p.mu]
  y = (x[order] - state.mean) / state.sigma  # (mu, n) steps of the selected
  y_w = w @ y
  b, d = _factor(state.cov)
  inv_sqrt = (b / d) @ b.T
  g = state.generation + 1
  ps = (1 - r["cs"]) * state.path_s + math.sqrt(r["cs"] * (2 - r["cs"]) * p.mueff) * inv_sqrt @ y_w
  ps_norm = jnp.linalg.norm(ps)
  hsig = ((ps_norm / jnp.sqrt(1 - (1 - r["cs"]) ** (2 * g)) / r["chi_n"]) < 1.4 + 2 / (p.n + 1)).astype(jnp.float32)
  pc = (1 - r["cc"]) * state.path_c + hsig * math.sqrt(r["cc"] * (2 - r["cc"]) * p.mueff) * y_w
  rank_mu = (y * w[:, None]).T @ y
  cov = ((1 - r["c1"] - r["cmu"]) * state.cov
         + r["c1"] * (jnp.outer(pc, pc) + (1 - hsig) * r["cc"] * (2 - r["cc"]) * state.cov)
         + r["cmu"] * rank_mu)
  sigma = state.sigma * jnp.exp((r["cs"] / r["damps"]) * (ps_norm / r["chi_n"] - 1))
  i = jnp.argmax(f)
  better = f[i] > state.best_fitness
  return state._replace(mean=state.mean + state.sigma * y_w, sigma=sigma, cov=cov, path_c=pc, path_s=ps,
                        generation=g, best=jnp.where(better, x[i], state.best),
                        best_fitness=jnp.where(better, f[i], state.best_fitness))


def search(fitness: Callable[[jax.Array], jax.Array], keys: jax.Array, p: CMAParams, generations: int,
           progress: Optional[Callable[[int, np.ndarray], None]] = None,
           states: Optional[CMAState] = None) -> tuple[CMAState, np.ndarray]:
  """Runs a stack of CMA-ES runs for ``generations``; host-side loop.

  Args:
    fitness: genomes (S, R, lam, n) -> fitness (S, R, lam), maximised (an evaluator's
      scores: C MuJoCo or MJX rollouts).
    keys: (S, R) PRNG keys, one per run (unused when ``states`` are given).
    progress: called after each generation with (generation, best fitness (S, R)).
    states: (S, R) runs to continue instead of new ones.

  Returns:
    The final states (S, R) and the best fitness so far after each generation
    (generations, S, R). Evaluations per run: ``generations * lam``.
  """
  vmap2 = lambda fn: jax.vmap(jax.vmap(fn))  # noqa: E731
  if states is None:
    states = jax.jit(vmap2(lambda k: init(k, p)))(keys)
  ask_all = jax.jit(vmap2(lambda s: ask(s, p)))
  tell_all = jax.jit(vmap2(lambda s, x, f: tell(s, x, f, p)))
  history = []
  for g in range(generations):
    x, states = ask_all(states)
    states = tell_all(states, x, jnp.asarray(fitness(x), jnp.float32))
    history.append(np.asarray(states.best_fitness))
    if progress is not None:
      progress(g + 1, history[-1])
  return states, np.stack(history)


def best_tries(states: CMAState, tries: int) -> CMAState:
  """Of (S, R x tries) runs, each run's best of its ``tries`` (S, R): runs r x tries ..
  r x tries + tries - 1 are run r's tries."""
  s, rk = np.shape(states.best_fitness)
  grouped = jax.tree.map(lambda a: a.reshape((s, rk // tries, tries) + a.shape[2:]), states)
  pick = jnp.argmax(grouped.best_fitness, axis=-1)  # (S, R)
  take = jax.vmap(jax.vmap(lambda a, i: a[i]))
  return jax.tree.map(lambda a: take(a, pick), grouped)
