"""The paper's real-valued genetic algorithm (section 3), as pure jit-able functions.

Fitness is **maximised** throughout this package; a NaN or infinite fitness counts as
the worst (``-inf``) and never survives selection while a finite one is left.

One generation, on a population whose every member has a fitness:

1. **Selection** (3.4): sort by fitness and keep the best ``P // 2`` (truncation; the
   survivors keep their fitness: the simulation is deterministic, so re-simulating
   them would return the same number).
2. **Crossover** (3.2): for each of the ``P - P // 2`` offspring, draw two parents
   uniformly (independently, so a pair can repeat a parent) from the survivors; with
   probability ``crossover_rate`` (0.9) cut both at one index ``c`` uniform in
   ``[0, G - 1]`` and join the first parent's genes ``[0, c)`` to the second parent's
   ``[c, G)``; otherwise the child copies the first parent.
3. **Mutation** (3.2): each gene of each *offspring* (survivors are not mutated) gets
   ``N(0, mutation_sigma**2)`` added with probability ``mutation_rate`` (0.05), then is
   clipped to ``[init_low, init_high]`` if ``clip`` (the paper's genome is "32 real
   values in [-1, 1]"; set ``clip=False`` to let weights leave that range).
4. The offspring are evaluated and join the survivors: population size stays ``P``.

Odd ``P`` works: ``P // 2`` survive and ``P - P // 2`` offspring are made.

Static sizes live in :class:`GAConfig`; the traced rates live in :class:`GAParams`, so
they can be vmapped or swept without recompiling. Operators act on one genome and are
batched with ``jax.vmap``; every call site gets its own PRNG key.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from mjx_recover.config.parts import GAConfig, GAParams


def small_program_options() -> dict:
  """XLA compiler options for the small programs around the rollouts (the GA's operators,
  MAP-Elites' archive, fitness): on the CPU, LLVM's optimisation of their PRNG code costs
  seconds a program and buys milliseconds a generation, against rollouts that take
  seconds, so it is off there (benchmarks/RESULTS.md, "Speed"). Their results are the same
  bits (tests/evolution/test_ga.py, test_repertoire.py). CMA-ES is not one of them: its
  covariance update rounds otherwise without the optimisation."""
  return {"xla_backend_optimization_level": 0} if jax.default_backend() == "cpu" else {}


def small_jit(fn, **options):
  """``jax.jit(fn, **options)`` for one of those small programs
  (:func:`small_program_options`), made at its first call: the backend is asked then, not
  when a module decorates ``fn`` (a process joins ``jax.distributed`` before that)."""
  jitted = None

  @functools.wraps(fn)
  def call(*args, **kwargs):
    nonlocal jitted
    if jitted is None:
      jitted = jax.jit(fn, compiler_options=small_program_options(), **options)
    return jitted(*args, **kwargs)

  return call


class GAState(NamedTuple):
  """One run's population; leading axes (scenarios, runs) are added by vmap.

  Attributes:
    population: (P, G) genomes.
    fitness: (P,) fitness of each genome (sanitised: non-finite -> -inf).
    key: PRNG key for the next generation.
  """

  population: jax.Array
  fitness: jax.Array
  key: jax.Array


def sanitize(fitness: jax.Array) -> jax.Array:
  """Non-finite fitness becomes the worst possible, ``-inf``."""
  return jnp.where(jnp.isfinite(fitness), fitness, -jnp.inf)


def init_population(key: jax.Array, cfg: GAConfig) -> jax.Array:
  """(P, G) genes uniform in [init_low, init_high] (section 3.1)."""
  return jax.random.uniform(key, (cfg.population, cfg.genome_size),
                            minval=cfg.init_low, maxval=cfg.init_high)


def select(population: jax.Array, fitness: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
  """Truncation selection: the ``n`` fittest genomes (P, G) -> (n, G), best first."""
  _, order = jax.lax.top_k(sanitize(fitness), n)
  return population[order], fitness[order]


def crossover(key: jax.Array, first: jax.Array, second: jax.Array, rate: jax.Array) -> jax.Array:
  """Single-point crossover of two genomes (G,): ``first[:c] ++ second[c:]``."""
  k_do, k_cut = jax.random.split(key)
  g = first.shape[-1]
  cut = jax.random.randint(k_cut, (), 0, g)
  child = jnp.where(jnp.arange(g) < cut, first, second)
  return jnp.where(jax.random.uniform(k_do) < rate, child, first)


def mutate(key: jax.Array, genome: jax.Array, params: GAParams, cfg: GAConfig) -> jax.Array:
  """Adds N(0, sigma^2) to each gene with probability ``mutation_rate``."""
  k_mask, k_noise = jax.random.split(key)
  hit = jax.random.uniform(k_mask, genome.shape) < params.mutation_rate
  out = genome + jnp.where(hit, params.mutation_sigma * jax.random.normal(k_noise, genome.shape), 0.0)
  return jnp.clip(out, cfg.init_low, cfg.init_high) if cfg.clip else out


def ask(state: GAState, params: GAParams, cfg: GAConfig) -> tuple[jax.Array, GAState]:
  """Makes the offspring of one generation.

  Returns:
    offspring: (P - P // 2, G) genomes to evaluate.
    state: with the population reduced to its survivors first (their fitness kept)
      and the key advanced; pass it to :func:`tell`.
  """
  key, k_pairs, k_cross, k_mut = jax.random.split(state.key, 4)
  parents, parent_fitness = select(state.population, state.fitness, cfg.survivors)
  pairs = jax.random.randint(k_pairs, (cfg.offspring, 2), 0, cfg.survivors)
  children = jax.vmap(crossover, in_axes=(0, 0, 0, None))(
      jax.random.split(k_cross, cfg.offspring), parents[pairs[:, 0]], parents[pairs[:, 1]],
      params.crossover_rate)
  children = jax.vmap(mutate, in_axes=(0, 0, None, None))(
      jax.random.split(k_mut, cfg.offspring), children, params, cfg)
  return children, GAState(population=parents, fitness=parent_fitness, key=key)


def tell(state: GAState, offspring: jax.Array, offspring_fitness: jax.Array) -> GAState:
  """Joins the evaluated offspring to the survivors that :func:`ask` left in ``state``."""
  return GAState(
      population=jnp.concatenate([state.population, offspring]),
      fitness=jnp.concatenate([state.fitness, sanitize(offspring_fitness)]),
      key=state.key,
  )


def best(state: GAState) -> tuple[jax.Array, jax.Array]:
  """The fittest genome (G,) and its fitness."""
  i = jnp.argmax(state.fitness)
  return state.population[i], state.fitness[i]


# Stacks of independent runs: arrays with leading axes (S, R), S scenarios x R runs.


class Stats(NamedTuple):
  """Per-generation statistics, each (S, R)."""

  best: jax.Array
  mean: jax.Array  # over finite fitnesses
  diverged: jax.Array  # offspring whose rollout went non-finite


def ask_all(states: GAState, params: GAParams, gcfg: GAConfig) -> tuple[jax.Array, GAState]:
  """:func:`ask` of every (scenario, run): offspring (S, R, O, G)."""
  return jax.vmap(jax.vmap(ask, in_axes=(0, None, None)), in_axes=(0, None, None))(states, params, gcfg)


def tell_all(states: GAState, offspring: jax.Array, f: jax.Array) -> tuple[GAState, Stats]:
  """:func:`tell` of every (scenario, run), and the generation's statistics."""
  states = jax.vmap(jax.vmap(tell))(states, offspring, f)
  finite = jnp.isfinite(states.fitness)
  mean = jnp.sum(jnp.where(finite, states.fitness, 0), -1) / jnp.maximum(jnp.sum(finite, -1), 1)
  return states, Stats(best=jnp.max(states.fitness, -1), mean=mean, diverged=jnp.sum(~jnp.isfinite(f), -1))


def tell_rescored(states: GAState, offspring: jax.Array, f: jax.Array
                  ) -> tuple[GAState, jax.Array, jax.Array]:
  """The arguments of :func:`tell_all` when survivors and offspring were scored together
  (``resample_starts``): ``f`` (S, R, P) replaces the survivors' fitness."""
  k = states.population.shape[-2]
  return states._replace(fitness=sanitize(jnp.asarray(f[..., :k], jnp.float32))), offspring, f[..., k:]


def initial_populations(keys: jax.Array, gcfg: GAConfig, seed_genome: Optional[jax.Array]
                        ) -> tuple[jax.Array, jax.Array]:
  """Random populations (S, R, P, G) from (S, R) keys, and the keys that follow.

  ``seed_genome`` (G,) takes slot 0 of every population; (S, K, G) the first K slots of
  every run of scenario s.
  """
  k_pop, k_next = jnp.moveaxis(jax.vmap(jax.vmap(jax.random.split))(keys), 2, 0)
  pop = jax.vmap(jax.vmap(lambda k: init_population(k, gcfg)))(k_pop)
  return (pop if seed_genome is None else place_seeds(pop, seed_genome)), k_next


def place_seeds(genomes: jax.Array, seeds) -> jax.Array:
  """(S, R, N, G) ``genomes`` with ``seeds`` in the first slots of every run: (G,) in
  slot 0, (S, K, G) in the first K slots of every run of scenario s."""
  seeds = jnp.asarray(seeds, genomes.dtype)
  if seeds.ndim == 1:
    return genomes.at[:, :, 0].set(seeds)
  if seeds.shape[0] != genomes.shape[0] or seeds.shape[1] > genomes.shape[2]:
    raise ValueError(f"seeds {seeds.shape} do not fit {genomes.shape[0]} scenarios' sets of {genomes.shape[2]}")
  return genomes.at[:, :, :seeds.shape[1]].set(seeds[:, None])


@functools.partial(small_jit, static_argnames=("seed", "scenarios", "runs", "stream"))
def run_keys(seed: int, scenarios: int, runs: int, stream: int) -> jax.Array:
  """(S, R) independent keys: run r of scenario s of stream ``stream`` (0 intact, 1 recovery).
  One small program (op by op, each fold-in would compile one of its own)."""
  base = jax.random.fold_in(jax.random.key(seed), stream)
  return jax.vmap(lambda s: jax.vmap(lambda r: jax.random.fold_in(jax.random.fold_in(base, s), r))(
      jnp.arange(runs)))(jnp.arange(scenarios))


def best_of(states: GAState) -> tuple[np.ndarray, np.ndarray]:
  """Best genome (S, R, G) and fitness (S, R) of every run."""
  population, fitness = np.asarray(states.population), np.asarray(states.fitness)
  i = np.argmax(fitness, axis=-1)
  genomes = np.take_along_axis(population, i[..., None, None], axis=-2)[..., 0, :]
  return genomes, np.take_along_axis(fitness, i[..., None], axis=-1)[..., 0]
