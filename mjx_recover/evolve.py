"""The host-side evolution loop over stacked GA runs, with checkpoints.

Every experiment evolves a stack of independent GA runs. Its arrays have leading axes
``(S, R)``: S damage scenarios (1 for the intact gait) and R independent runs, each with
its own PRNG stream. One generation of all of them is one jitted function of an
evaluator (:mod:`mjx_recover.evaluators`); :func:`evolve` only runs chunks of
generations, reports progress through a callback and saves checkpoints.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from mjx_recover import damage as dmg
from mjx_recover import ga
from mjx_recover.config import Config

if TYPE_CHECKING:
  from mjx_recover.checkpoint import Snapshot
  from mjx_recover.evaluators import Restart


class Stats(NamedTuple):
  """Per-generation statistics, each (S, R)."""

  best: jax.Array
  mean: jax.Array  # over finite fitnesses
  diverged: jax.Array  # offspring whose rollout went non-finite


def ask_all(states: ga.GAState, params: ga.GAParams, gcfg: ga.GAConfig) -> tuple[jax.Array, ga.GAState]:
  """:func:`ga.ask` of every (scenario, run): offspring (S, R, O, G)."""
  return jax.vmap(jax.vmap(ga.ask, in_axes=(0, None, None)), in_axes=(0, None, None))(states, params, gcfg)


def tell_all(states: ga.GAState, offspring: jax.Array, f: jax.Array) -> tuple[ga.GAState, Stats]:
  """:func:`ga.tell` of every (scenario, run), and the generation's statistics."""
  states = jax.vmap(jax.vmap(ga.tell))(states, offspring, f)
  finite = jnp.isfinite(states.fitness)
  mean = jnp.sum(jnp.where(finite, states.fitness, 0), -1) / jnp.maximum(jnp.sum(finite, -1), 1)
  return states, Stats(best=jnp.max(states.fitness, -1), mean=mean, diverged=jnp.sum(~jnp.isfinite(f), -1))


def scored_per_generation(cfg: Config) -> int:
  """Genomes of a run scored each generation: the offspring, or with ``resample_starts``
  the whole population (the survivors again, from the generation's new starts)."""
  return cfg.population if cfg.resample_starts else cfg.ga.offspring


def tell_rescored(states: ga.GAState, offspring: jax.Array, f: jax.Array
                  ) -> tuple[ga.GAState, jax.Array, jax.Array]:
  """The arguments of :func:`tell_all` when survivors and offspring were scored together
  (``resample_starts``): ``f`` (S, R, P) replaces the survivors' fitness."""
  k = states.population.shape[-2]
  return states._replace(fitness=ga.sanitize(jnp.asarray(f[..., :k], jnp.float32))), offspring, f[..., k:]


def initial_populations(keys: jax.Array, gcfg: ga.GAConfig, seed_genome: Optional[jax.Array]
                        ) -> tuple[jax.Array, jax.Array]:
  """Random populations (S, R, P, G) from (S, R) keys, and the keys that follow.

  ``seed_genome`` (G,) takes slot 0 of every population; (S, K, G) the first K slots of
  every run of scenario s.
  """
  k_pop, k_next = jnp.moveaxis(jax.vmap(jax.vmap(jax.random.split))(keys), 2, 0)
  pop = jax.vmap(jax.vmap(lambda k: ga.init_population(k, gcfg)))(k_pop)
  if seed_genome is not None and seed_genome.ndim == 1:
    pop = pop.at[:, :, 0].set(seed_genome)
  elif seed_genome is not None:
    pop = pop.at[:, :, :seed_genome.shape[1]].set(seed_genome[:, None].astype(pop.dtype))
  return pop, k_next


def run_keys(seed: int, scenarios: int, runs: int, stream: int) -> jax.Array:
  """(S, R) independent keys: run r of scenario s of stream ``stream`` (0 intact, 1 recovery)."""
  base = jax.random.fold_in(jax.random.key(seed), stream)
  return jax.vmap(lambda s: jax.vmap(lambda r: jax.random.fold_in(jax.random.fold_in(base, s), r))(
      jnp.arange(runs)))(jnp.arange(scenarios))


def evolution_rollouts(cfg: Config, scenarios: int, runs: int) -> int:
  """Rollouts of one :func:`evolve`: the initial populations, then every generation's scored genomes."""
  return scenarios * runs * cfg.starts * (cfg.population + cfg.generations * scored_per_generation(cfg))


def chunk_length(generations: int, chunk: int) -> int:
  """The largest divisor of ``generations`` not above ``chunk``: one compiled chunk shape."""
  return max(d for d in range(1, min(chunk, generations) + 1) if generations % d == 0)


class Progress(NamedTuple):
  generation: int
  generations: int
  best: float
  mean: float
  steps_per_s: float
  diverged: int


class Interrupted(Exception):
  """The run was asked to stop (SIGINT/SIGTERM); a checkpoint of ``generation`` was written."""

  def __init__(self, generation: int, generations: int):
    super().__init__(f"stopped after generation {generation} of {generations}")
    self.generation, self.generations = generation, generations


class EvolveResult(NamedTuple):
  """Host-side (numpy) result of :func:`evolve`; axes (S, R, ...)."""

  states: ga.GAState  # device arrays (the key cannot be a numpy array)
  initial_fitness: np.ndarray  # (S, R, P)
  history: Stats  # each (generations, S, R)
  compile_s: float
  run_s: float
  env_steps: int
  resumed_from: int = 0  # generation restored from a checkpoint (0: none)


def _snapshot(generation, states, f0, history, env_steps, baseline, generations):
  """A checkpoint of the loop's state; the history is padded to ``generations`` rows."""
  from mjx_recover.checkpoint import Snapshot
  hist = []
  for k in Stats._fields:
    h = np.concatenate([getattr(x, k) for x in history])
    hist.append(np.concatenate([h, np.zeros((generations - len(h),) + h.shape[1:], h.dtype)]))
  return Snapshot(generation=generation, population=states.population, fitness=states.fitness,
                  key_data=jax.random.key_data(states.key), initial_fitness=f0,
                  best=hist[0], mean=hist[1], diverged=hist[2], env_steps=env_steps, baseline=baseline)


def _snapshot_like(cfg: Config, keys: jax.Array, baseline) -> Snapshot:
  """The shapes and dtypes of a checkpoint of this evolution."""
  from mjx_recover.checkpoint import Snapshot
  s, r = keys.shape
  p, g, n = cfg.population, cfg.ga.genome_size, cfg.generations
  sds = jax.ShapeDtypeStruct
  return Snapshot(generation=0, population=sds((s, r, p, g), jnp.float32), fitness=sds((s, r, p), jnp.float32),
                  key_data=jax.eval_shape(jax.random.key_data, keys),
                  initial_fitness=sds((s, r, p), jnp.float32), best=sds((n, s, r), jnp.float32),
                  mean=sds((n, s, r), jnp.float32), diverged=sds((n, s, r), jnp.int32), env_steps=0,
                  baseline=None if baseline is None else sds(baseline.shape, jnp.float32))


def evolve(ev, scenarios: dmg.Scenario, keys: jax.Array, baseline=None, seed_genome=None,
           progress: Optional[Callable[[Progress], None]] = None, checkpoints=None,
           should_stop: Optional[Callable[[], bool]] = None, params: Optional[ga.GAParams] = None,
           restarts: Optional[Callable[[int], Restart]] = None) -> EvolveResult:
  """Evolves every (scenario, run) for ``cfg.generations``; host-side driver.

  Impure: it times, calls ``progress`` after every chunk, and blocks on the device.

  Args:
    ev: the evaluator (:class:`Evaluator` or :class:`PoolEvaluator`); its fitness kind
      decides what is maximised.
    scenarios: stacked scenarios, leading axis S x ``cfg.starts`` (each scenario from every
      start pose: :func:`mjx_recover.experiment.start_scenarios`).
    keys: (S, R) PRNG keys, one per run.
    baseline: (S, samples, 2) baseline per scenario, for recovery fitness.
    seed_genome: (G,) genome placed in every initial population (recovery_init "intact"),
      or (S, K, G) genomes in the first K slots of each scenario's ("repertoire").
    progress: called with a :class:`Progress` after each chunk.
    checkpoints: a :class:`mjx_recover.checkpoint.Checkpoints`; the run continues from
      its latest readable step, and saves after the initial evaluation, every
      ``checkpoints.every`` generations (at chunk ends) and at the end.
    should_stop: polled after every chunk; when true, a checkpoint is written and
      :class:`Interrupted` raised.
    params: GA rates instead of the config's (traced: no recompilation).
    restarts: with ``cfg.resample_starts``, the starts of a generation (1, 2, ...; the
      initial population is scored on ``scenarios`` as they are), a
      :class:`mjx_recover.evaluators.Restart`: :func:`mjx_recover.experiment.generation_starts`.
  """
  cfg = ev.cfg
  if (restarts is None) == cfg.resample_starts:
    raise ValueError("resample_starts needs the generations' start poses (restarts), and only it takes them")
  sc = ev.place(jax.tree.map(jnp.asarray, scenarios))
  base = None if baseline is None else ev.place(jnp.asarray(baseline, jnp.float32))
  seed = None if seed_genome is None else ev.place(jnp.asarray(seed_genome))
  params = ev.place(jax.tree.map(jnp.float32, params or cfg.ga_params))
  keys = ev.place(keys)
  length = chunk_length(cfg.generations, cfg.chunk)
  s, r = keys.shape
  per_gen_steps = s * r * cfg.starts * scored_per_generation(cfg) * ev.physics_steps

  def chunk_starts(first: int):
    """The starts of generations first .. first + length - 1 stacked (leading axis length), or None."""
    if restarts is None:
      return None
    return ev.place(jax.tree.map(lambda *x: jnp.asarray(np.stack(x), jnp.float32),
                                 *[restarts(g) for g in range(first, first + length)]))

  restored = None
  if checkpoints is not None:
    like = _snapshot_like(cfg, keys, base)
    restored = checkpoints.latest(like, sharding=ev.replicated)
    if restored is not None and restored.generation % length:
      raise ValueError(f"checkpoint at generation {restored.generation} does not fall on a chunk "
                       f"boundary of {length}; resume with the chunk it was written with")
  compile_before = ev.compile_s
  done = 0 if restored is None else restored.generation
  if done < cfg.generations:
    ev.prepare(keys, sc, base, seed, params, length, initial=restored is None,
               restarts=chunk_starts(done + 1))
  compile_s = ev.compile_s - compile_before
  t_run = time.perf_counter()
  if restored is None:
    states, f0 = ev.start(keys, sc, base, seed)
    f0 = np.asarray(f0)
    history = [Stats(np.zeros((0, s, r), np.float32), np.zeros((0, s, r), np.float32),
                     np.zeros((0, s, r), np.int32))]
    env_steps = s * r * cfg.starts * cfg.population * ev.physics_steps
  else:
    states = ev.place(ga.GAState(population=jnp.asarray(restored.population),
                                 fitness=jnp.asarray(restored.fitness),
                                 key=jax.random.wrap_key_data(jnp.asarray(restored.key_data))))
    f0 = np.asarray(restored.initial_fitness)
    history = [Stats(*(np.asarray(getattr(restored, k))[:done] for k in Stats._fields))]
    env_steps = restored.env_steps
    if base is not None and not np.array_equal(np.asarray(restored.baseline), np.asarray(base)):
      from mjx_recover.checkpoint import CheckpointError
      raise CheckpointError(f"the checkpoint in {checkpoints.path} was evolved against another intact "
                            "baseline trajectory than this run's")

  def save():
    checkpoints.save(_snapshot(done, states, f0, history, env_steps, base, cfg.generations))

  if checkpoints is not None and restored is None:
    save()
  saved_at = done
  while done < cfg.generations:
    if should_stop is not None and should_stop():
      if checkpoints is not None and saved_at != done:
        save()
      raise Interrupted(done if checkpoints is not None else 0, cfg.generations)
    t = time.perf_counter()
    states, stats = ev.advance(states, sc, base, params, length, restarts=chunk_starts(done + 1))
    history.append(stats)
    done += length
    env_steps += per_gen_steps * length
    if checkpoints is not None and (done - saved_at >= checkpoints.every or done == cfg.generations):
      save()
      saved_at = done
    if progress is not None:
      dt = time.perf_counter() - t
      progress(Progress(generation=done, generations=cfg.generations,
                        best=float(np.max(stats.best[-1])), mean=float(np.mean(stats.mean[-1])),
                        steps_per_s=per_gen_steps * length / dt, diverged=int(stats.diverged.sum())))
  run_s = time.perf_counter() - t_run
  hist = Stats(*(np.concatenate([getattr(h, name) for h in history]) for name in Stats._fields))
  return EvolveResult(states=states, initial_fitness=f0, history=hist, compile_s=compile_s,
                      run_s=run_s, env_steps=env_steps, resumed_from=0 if restored is None else restored.generation)


def best_of(states: ga.GAState) -> tuple[np.ndarray, np.ndarray]:
  """Best genome (S, R, G) and fitness (S, R) of every run."""
  population, fitness = np.asarray(states.population), np.asarray(states.fitness)
  i = np.argmax(fitness, axis=-1)
  genomes = np.take_along_axis(population, i[..., None, None], axis=-2)[..., 0, :]
  return genomes, np.take_along_axis(fitness, i[..., None], axis=-1)[..., 0]
