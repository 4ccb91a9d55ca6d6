"""The GA operators do what the paper says, and a whole loop compiles once under scan."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_recover.evolution import ga

G = 32


def test_crossover_cuts_once_and_takes_each_side_from_its_parent():
  first, second = jnp.zeros(G), jnp.ones(G)
  keys = jax.random.split(jax.random.key(0), 4000)
  children = np.asarray(jax.vmap(ga.crossover, in_axes=(0, None, None, None))(keys, first, second, 1.0))
  cuts = []
  for child in children:
    cut = int(np.argmax(child)) if child.any() else G
    # Genes before the cut from the first parent, from the cut on from the second.
    np.testing.assert_array_equal(child[:cut], 0.0)
    np.testing.assert_array_equal(child[cut:], 1.0)
    cuts.append(cut)
  # The cut index is uniform over [0, G - 1] (a cut at 0 copies the second parent).
  assert min(cuts) == 0 and max(cuts) == G - 1
  counts = np.bincount(cuts, minlength=G)
  assert counts.min() > 4000 / G * 0.5


def test_crossover_rate_is_the_probability_of_a_cut():
  first, second = jnp.zeros(G), jnp.ones(G)
  keys = jax.random.split(jax.random.key(1), 20000)
  children = jax.vmap(ga.crossover, in_axes=(0, None, None, None))(keys, first, second, 0.9)
  copied = np.asarray(jnp.all(children == 0, axis=1))
  # A copy of the first parent happens without a cut (p 0.1), never with one.
  assert abs(copied.mean() - 0.1) < 0.01
  children = jax.vmap(ga.crossover, in_axes=(0, None, None, None))(keys, first, second, 0.0)
  assert np.all(np.asarray(children) == 0)


def test_mutation_hits_genes_with_probability_005():
  cfg = ga.GAConfig(clip=False)
  params = ga.GAParams()
  genomes = jnp.zeros((5000, G))
  keys = jax.random.split(jax.random.key(2), 5000)
  out = np.asarray(jax.vmap(ga.mutate, in_axes=(0, 0, None, None))(keys, genomes, params, cfg))
  hit = out != 0
  assert abs(hit.mean() - 0.05) < 0.003  # 160,000 genes: 5 standard errors is 0.0027
  assert abs(out[hit].std() - 1.0) < 0.03  # the added noise is N(0, 1)


def test_mutation_clips_to_the_genome_range():
  cfg = ga.GAConfig(clip=True)
  params = ga.GAParams(mutation_rate=1.0, mutation_sigma=5.0)
  out = ga.mutate(jax.random.key(3), jnp.full((10000,), 0.9), params, cfg)
  assert float(out.max()) == 1.0 and float(out.min()) == -1.0


def test_truncation_keeps_exactly_the_best_half():
  rng = np.random.default_rng(0)
  fitness = rng.normal(size=50).astype(np.float32)
  population = np.arange(50, dtype=np.float32)[:, None] * np.ones((1, G), np.float32)
  kept, kept_fitness = ga.select(jnp.asarray(population), jnp.asarray(fitness), 25)
  expected = np.argsort(-fitness)[:25]
  np.testing.assert_array_equal(np.asarray(kept)[:, 0], expected)
  np.testing.assert_array_equal(kept_fitness, fitness[expected])


def test_nan_fitness_ranks_last():
  fitness = jnp.array([0.5, jnp.nan, -3.0, jnp.inf, 2.0, -jnp.inf, jnp.nan, 1.0])
  population = jnp.arange(8.0)[:, None] * jnp.ones((1, 4))
  kept, _ = ga.select(population, fitness, 4)
  # +inf is not a real fitness either: only finite values win.
  assert sorted(np.asarray(kept)[:, 0].tolist()) == [0.0, 2.0, 4.0, 7.0]
  assert np.asarray(ga.sanitize(fitness))[1] == -np.inf


def test_ask_keeps_survivors_and_breeds_from_them():
  cfg = ga.GAConfig(population=10, genome_size=G)
  params = ga.GAParams(mutation_rate=0.0)
  pop = jax.random.uniform(jax.random.key(4), (10, G), minval=-1, maxval=1)
  fitness = jnp.arange(10.0)
  state = ga.GAState(population=pop, fitness=fitness, key=jax.random.key(5))
  offspring, reduced = ga.ask(state, params, cfg)
  assert offspring.shape == (5, G)
  survivors = np.asarray(pop)[::-1][:5]
  np.testing.assert_array_equal(reduced.population, survivors)  # best first, unmutated
  # Without mutation every offspring gene is the same gene of some survivor.
  for child in np.asarray(offspring):
    assert all(np.any(survivors[:, i] == child[i]) for i in range(G))
  new = ga.tell(reduced, offspring, jnp.array([jnp.nan, 1, 2, 3, 4.0]))
  assert new.population.shape == (10, G)
  assert float(new.fitness[5]) == -np.inf


def test_odd_population_keeps_its_size():
  cfg = ga.GAConfig(population=7, genome_size=3)
  assert (cfg.survivors, cfg.offspring) == (3, 4)


@pytest.mark.parametrize("population", [0, 1])
def test_too_small_population_is_refused(population):
  with pytest.raises(ValueError, match="population"):
    ga.GAConfig(population=population)


def test_loop_under_scan_compiles_once_and_optimises(compile_counter):
  """A 60-generation ask/eval/tell loop on a sphere function, as one program."""
  cfg = ga.GAConfig(population=20, genome_size=8)
  params = ga.GAParams()
  target = jnp.linspace(-0.5, 0.5, 8)

  def fitness(x):
    return -jnp.sum((x - target) ** 2, axis=-1)

  @functools.partial(jax.jit, static_argnames="n")
  def run(key, n):
    k_init, k_state = jax.random.split(key)
    pop = ga.init_population(k_init, cfg)
    state = ga.GAState(pop, fitness(pop), k_state)

    def generation(state, _):
      offspring, state = ga.ask(state, params, cfg)
      state = ga.tell(state, offspring, fitness(offspring))
      return state, jnp.max(state.fitness)

    return jax.lax.scan(generation, state, None, length=n)

  before = compile_counter.count
  state0, best0 = run(jax.random.key(7), 60)
  state1, best1 = run(jax.random.key(8), 60)
  assert compile_counter.count - before == 1
  best0 = np.asarray(best0)
  assert np.all(np.diff(best0) >= 0)  # elitism: the best never gets worse
  assert best0[-1] > best0[0] / 5  # the squared error shrank at least five-fold
  # Same key, same result, bit for bit.
  again, _ = run(jax.random.key(7), 60)
  np.testing.assert_array_equal(again.population, state0.population)


def test_small_programs_compile_cheaper_to_the_same_bits():
  """The GA's ask and tell and the paper's trajectory error (the sum of 100 distances),
  compiled with :func:`ga.small_program_options` (no LLVM optimisation on the CPU), give
  the bits of the default compilation."""
  cfg, params = ga.GAConfig(population=8, genome_size=G), ga.GAParams()
  state = ga.GAState(jax.random.uniform(jax.random.key(7), (8, G), minval=-1, maxval=1),
                     jax.random.normal(jax.random.key(8), (8,)), jax.random.key(9))
  xy = jax.random.normal(jax.random.key(10), (4, 100, 2))

  def generation(state):
    offspring, state = ga.ask(state, params, cfg)
    error = jnp.sum(jnp.linalg.norm(xy - xy[:1], axis=-1), axis=-1)  # (O,)
    state = ga.tell(state, offspring, -error)
    return state.population, state.fitness, jax.random.key_data(state.key)

  assert ga.small_program_options() == {"xla_backend_optimization_level": 0}  # this suite runs on the CPU
  for a, b in zip(jax.jit(generation)(state), ga.small_jit(generation)(state)):
    np.testing.assert_array_equal(a, b)
