"""The host-side evolution loop over stacked GA runs, with checkpoints.

Every experiment evolves a stack of independent GA runs. Its arrays have leading axes
``(S, R)``: S damage scenarios (1 for the intact gait) and R independent runs, each with
its own PRNG stream. One generation of all of them is one call of an evaluator's
rollout program between the GA's small programs (:mod:`mjx_recover.evaluators`);
:func:`evolve` runs chunks of generations, reports progress through a callback after each
and saves checkpoints at their ends.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from mjx_recover.sim import damage as dmg
from mjx_recover.evolution import ga
from mjx_recover.evolution.ga import Stats
from mjx_recover.config import Config

if TYPE_CHECKING:
  from mjx_recover.storage.checkpoint import Snapshot


def scored_per_generation(cfg: Config) -> int:
  """Genomes of a run scored each generation: the offspring, or with ``resample_starts``
  the whole population (the survivors again, from the generation's new starts)."""
  return cfg.population if cfg.resample_starts else cfg.ga.offspring


def generation_batch(cfg: Config, scenarios: int, runs: int) -> int:
  """Rollouts one generation of :func:`evolve` scores at a time, over every scenario and run."""
  return scenarios * runs * cfg.starts * scored_per_generation(cfg)


def evolution_rollouts(cfg: Config, scenarios: int, runs: int) -> int:
  """Rollouts of one :func:`evolve`: the initial populations, then every generation's scored genomes."""
  return scenarios * runs * cfg.starts * (cfg.population + cfg.generations * scored_per_generation(cfg))


def chunk_length(generations: int, chunk: int) -> int:
  """The largest divisor of ``generations`` not above ``chunk``: every chunk the same length."""
  return max(d for d in range(1, min(chunk, generations) + 1) if generations % d == 0)


class Progress(NamedTuple):
  """One chunk's report to :func:`evolve`'s ``progress`` callback (fitness as maximised)."""

  generation: int
  generations: int
  best: float
  mean: float
  steps_per_s: float
  diverged: int
  # the evaluator's fitness kind: "recovery" is minus the trajectory error; "archive" is
  # MAP-Elites' (best distance, mean the share of the cells filled)
  fitness: str = "distance_x"


class Interrupted(Exception):
  """The run was asked to stop (SIGINT/SIGTERM); a checkpoint of ``generation`` was written."""

  def __init__(self, generation: int, generations: int, before: str = "", during: str = "",
               unit: str = "generation"):
    super().__init__(f"stopped before {before}" if before else
                     f"stopped during {during}, which starts again on --resume" if during else
                     f"stopped after {unit} {generation} of {generations}")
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
  final: Optional[dict] = None  # MAP-Elites' final choice (search.reselect): final_genomes, final_distance_x


def _snapshot(generation, states, f0, history, env_steps, baseline, generations):
  """A checkpoint of the loop's state; the history is padded to ``generations`` rows."""
  from mjx_recover.storage.checkpoint import Snapshot
  hist = []
  for k in Stats._fields:
    h = np.concatenate([getattr(x, k) for x in history])
    hist.append(np.concatenate([h, np.zeros((generations - len(h),) + h.shape[1:], h.dtype)]))
  return Snapshot(generation=generation, population=states.population, fitness=states.fitness,
                  key_data=jax.random.key_data(states.key), initial_fitness=f0,
                  best=hist[0], mean=hist[1], diverged=hist[2], env_steps=env_steps, baseline=baseline)


def _snapshot_like(cfg: Config, keys: jax.Array, baseline) -> Snapshot:
  """The shapes and dtypes of a checkpoint of this evolution."""
  from mjx_recover.storage.checkpoint import Snapshot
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
           restarts: Optional[Callable[[int], dmg.Restart]] = None) -> EvolveResult:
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
      from mjx_recover.storage.checkpoint import CheckpointError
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
                        steps_per_s=per_gen_steps * length / dt, diverged=int(stats.diverged.sum()),
                        fitness=ev.kind))
  run_s = time.perf_counter() - t_run
  hist = Stats(*(np.concatenate([getattr(h, name) for h in history]) for name in Stats._fields))
  return EvolveResult(states=states, initial_fitness=f0, history=hist, compile_s=compile_s,
                      run_s=run_s, env_steps=env_steps, resumed_from=0 if restored is None else restored.generation)
