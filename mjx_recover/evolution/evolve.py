"""The host-side evolution loops over stacked GA (or CMA-ES) runs, with checkpoints.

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

from mjx_recover.sim import damage as dmg
from mjx_recover.evolution import cmaes, ga
from mjx_recover.evolution.ga import Stats
from mjx_recover.config import Config

if TYPE_CHECKING:
  from mjx_recover.storage.checkpoint import Snapshot


def scored_per_generation(cfg: Config) -> int:
  """Genomes of a run scored each generation: the offspring, or with ``resample_starts``
  the whole population (the survivors again, from the generation's new starts)."""
  return cfg.population if cfg.resample_starts else cfg.ga.offspring


def evolution_rollouts(cfg: Config, scenarios: int, runs: int) -> int:
  """Rollouts of one :func:`evolve`: the initial populations, then every generation's scored genomes."""
  return scenarios * runs * cfg.starts * (cfg.population + cfg.generations * scored_per_generation(cfg))


def chunk_length(generations: int, chunk: int) -> int:
  """The largest divisor of ``generations`` not above ``chunk``: one compiled chunk shape."""
  return max(d for d in range(1, min(chunk, generations) + 1) if generations % d == 0)


class Progress(NamedTuple):
  """One chunk's report to :func:`evolve`'s ``progress`` callback (fitness as maximised)."""

  generation: int
  generations: int
  best: float
  mean: float
  steps_per_s: float
  diverged: int
  fitness: str = "distance_x"  # the evaluator's fitness kind: "recovery" is minus the trajectory error


class Interrupted(Exception):
  """The run was asked to stop (SIGINT/SIGTERM); a checkpoint of ``generation`` was written."""

  def __init__(self, generation: int, generations: int, before: str = "", during: str = ""):
    super().__init__(f"stopped before {before}" if before else
                     f"stopped during {during}, which starts again on --resume" if during else
                     f"stopped after generation {generation} of {generations}")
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




# CMA-ES's initial step size, in genome units (the genome range is [-1, 1]).
CMAES_SIGMA0 = 0.5


def cmaes_params(cfg: Config) -> cmaes.CMAParams:
  """CMA-ES that scores what the GA scores each generation: lambda = its offspring."""
  return cmaes.CMAParams(n=cfg.ga.genome_size, lam=cfg.ga.offspring, low=cfg.ga.init_low,
                         high=cfg.ga.init_high, sigma0=CMAES_SIGMA0)


def cmaes_generations(cfg: Config) -> int:
  """CMA-ES generations with the GA's evaluations per run: its initial population, then
  its offspring in each of ``cfg.generations`` (the paper's 50 + 300 x 25 = 302 x 25)."""
  return cfg.generations + -(-cfg.population // cfg.ga.offspring)


def _cmaes_snapshot(generation, states, history, env_steps, baseline, generations):
  from mjx_recover.storage.checkpoint import CMASnapshot
  hist = {}
  for k, name in zip(Stats._fields, ("best", "mean_fitness", "diverged")):
    h = np.concatenate([getattr(x, k) for x in history])
    hist[name] = np.concatenate([h, np.zeros((generations - len(h),) + h.shape[1:], h.dtype)])
  return CMASnapshot(generation=generation, mean=states.mean, sigma=states.sigma, cov=states.cov,
                     path_c=states.path_c, path_s=states.path_s, best_genome=states.best,
                     best_fitness=states.best_fitness, key_data=jax.random.key_data(states.key),
                     env_steps=env_steps, baseline=baseline, **hist)


def _cmaes_like(p: cmaes.CMAParams, keys: jax.Array, baseline, generations: int):
  """The shapes and dtypes of a checkpoint of this CMA-ES."""
  from mjx_recover.storage.checkpoint import CMASnapshot
  s, r = keys.shape
  f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)  # noqa: E731
  return CMASnapshot(generation=0, mean=f32(s, r, p.n), sigma=f32(s, r), cov=f32(s, r, p.n, p.n),
                     path_c=f32(s, r, p.n), path_s=f32(s, r, p.n), best_genome=f32(s, r, p.n),
                     best_fitness=f32(s, r), key_data=jax.eval_shape(jax.random.key_data, keys),
                     best=f32(generations, s, r), mean_fitness=f32(generations, s, r),
                     diverged=jax.ShapeDtypeStruct((generations, s, r), jnp.int32), env_steps=0,
                     baseline=None if baseline is None else f32(*baseline.shape))


def _cmaes_state(snap) -> cmaes.CMAState:
  """The runs' states from a checkpoint; each run's own generation count is the snapshot's."""
  s = jnp.asarray
  return cmaes.CMAState(mean=s(snap.mean), sigma=s(snap.sigma), cov=s(snap.cov), path_c=s(snap.path_c),
                        path_s=s(snap.path_s), generation=jnp.full(np.shape(snap.sigma), snap.generation, jnp.int32),
                        best=s(snap.best_genome), best_fitness=s(snap.best_fitness),
                        key=jax.random.wrap_key_data(s(snap.key_data)))


def evolve_cmaes(ev, scenarios: dmg.Scenario, keys: jax.Array, baseline=None, means=None,
                 progress: Optional[Callable[[Progress], None]] = None, checkpoints=None,
                 should_stop: Optional[Callable[[], bool]] = None) -> EvolveResult:
  """CMA-ES (:mod:`mjx_recover.evolution.cmaes`) for every (scenario, run), with the
  GA's evaluations per run (:func:`cmaes_params`, :func:`cmaes_generations`); host-side
  driver with :func:`evolve`'s progress, checkpoints and stop.

  On MJX a chunk of generations is one program (``lax.scan`` of ask, rollouts, tell); on
  the C MuJoCo pool the rollouts of each generation run between two small programs.

  Args:
    means: (S, R, G) each run's initial mean (None: uniform in the genome range).
    The others as :func:`evolve`'s.

  Returns:
    An :class:`EvolveResult` whose ``states`` hold the best genome of every run as a
    population of one (so :func:`ga.best_of` reads both), ``history.best`` the best
    fitness so far after each generation and ``initial_fitness`` (S, R, 1) the first
    generation's best.
  """
  cfg = ev.cfg
  p, generations = cmaes_params(cfg), cmaes_generations(cfg)
  sc = ev.place(jax.tree.map(jnp.asarray, scenarios))
  base = None if baseline is None else ev.place(jnp.asarray(baseline, jnp.float32))
  keys = ev.place(keys)
  s, r = keys.shape
  length = chunk_length(generations, cfg.chunk)
  per_gen_steps = s * r * cfg.starts * p.lam * ev.physics_steps
  vmap2 = lambda fn: jax.vmap(jax.vmap(fn))  # noqa: E731
  ask_all = vmap2(lambda st: cmaes.ask(st, p))
  tell_all = vmap2(lambda st, x, f: cmaes.tell(st, x, f, p))

  def told(states, x, f):
    f = ga.sanitize(f)
    finite = jnp.isfinite(f)
    mean = jnp.sum(jnp.where(finite, f, 0.0), -1) / jnp.maximum(jnp.sum(finite, -1), 1)
    states = tell_all(states, x, f)
    return states, Stats(best=states.best_fitness, mean=mean, diverged=jnp.sum(~finite, -1).astype(jnp.int32))

  if ev.backend == "mujoco":  # host rollouts between two programs
    ask_j, told_j = jax.jit(ask_all), jax.jit(told)

    def advance(states, n):
      stats = []
      for _ in range(n):
        x, states = ask_j(states)
        states, st = told_j(states, x, jnp.asarray(ev._fitness(sc, base, x), jnp.float32))
        stats.append(jax.tree.map(np.asarray, st))
      return states, Stats(*(np.stack([getattr(t, k) for t in stats]) for k in Stats._fields))
  else:
    def chunk(states, sc, base, length):
      def generation(st, _):
        x, st = ask_all(st)
        return told(st, x, ev._fitness(sc, base, x))
      return jax.lax.scan(generation, states, None, length=length)

    out = {} if ev.replicated is None else {"out_shardings": ev.replicated}
    chunk_j = jax.jit(chunk, static_argnames=("length",), donate_argnums=(0,), **out)

    def advance(states, n):
      states, st = ev.compiled(chunk_j, states, sc, base, length=n)(states, sc, base)
      return states, jax.tree.map(np.asarray, st)

  restored = None
  if checkpoints is not None:
    like = _cmaes_like(p, keys, base, generations)
    restored = checkpoints.latest(like, sharding=ev.replicated)
    if restored is not None and restored.generation % length:
      raise ValueError(f"checkpoint at generation {restored.generation} does not fall on a chunk "
                       f"boundary of {length}; resume with the chunk it was written with")
  t_run = time.perf_counter()
  if restored is None:
    init = (lambda k, m: cmaes.init(k, p, m)) if means is not None else (lambda k, m: cmaes.init(k, p))
    states = jax.jit(vmap2(init))(keys, None if means is None else ev.place(jnp.asarray(means, jnp.float32)))
    history, env_steps, done = [], 0, 0
  else:
    if base is not None and not np.array_equal(np.asarray(restored.baseline), np.asarray(base)):
      from mjx_recover.storage.checkpoint import CheckpointError
      raise CheckpointError(f"the checkpoint in {checkpoints.path} was evolved against another intact "
                            "baseline trajectory than this run's")
    states, done, env_steps = ev.place(_cmaes_state(restored)), restored.generation, restored.env_steps
    history = [Stats(*(np.asarray(getattr(restored, k))[:done] for k in ("best", "mean_fitness", "diverged")))]
  compile_before = ev.compile_s
  saved_at = done
  while done < generations:
    if should_stop is not None and should_stop():
      if checkpoints is not None and saved_at != done:
        checkpoints.save(_cmaes_snapshot(done, states, history, env_steps, base, generations))
      raise Interrupted(done if checkpoints is not None else 0, generations)
    t = time.perf_counter()
    states, stats = advance(states, length)
    history.append(stats)
    done += length
    env_steps += per_gen_steps * length
    if checkpoints is not None and (done - saved_at >= checkpoints.every or done == generations):
      checkpoints.save(_cmaes_snapshot(done, states, history, env_steps, base, generations))
      saved_at = done
    if progress is not None:
      dt = time.perf_counter() - t
      progress(Progress(generation=done, generations=generations, best=float(np.max(stats.best[-1])),
                        mean=float(np.mean(stats.mean[-1])), steps_per_s=per_gen_steps * length / dt,
                        diverged=int(stats.diverged.sum()), fitness=ev.kind))
  compile_s = ev.compile_s - compile_before
  run_s = time.perf_counter() - t_run - compile_s
  hist = Stats(*(np.concatenate([getattr(h, name) for h in history]) for name in Stats._fields))
  best = ga.GAState(population=states.best[..., None, :], fitness=states.best_fitness[..., None], key=states.key)
  return EvolveResult(states=best, initial_fitness=hist.best[0][..., None], history=hist, compile_s=compile_s,
                      run_s=run_s, env_steps=env_steps, resumed_from=0 if restored is None else restored.generation)


def damaged_generations(cfg: Config) -> int:
  """Generations of a damaged body's search (:func:`evolve_damaged`)."""
  return cmaes_generations(cfg) if cfg.recovery_method == "cmaes" else cfg.generations


def evolve_damaged(ev, scenarios: dmg.Scenario, keys: jax.Array, baseline=None, seed_genome=None,
                   progress=None, checkpoints=None, should_stop=None, restarts=None) -> EvolveResult:
  """A damaged body's search (recovery, upper bound) by ``cfg.recovery_method``: the
  paper's GA (:func:`evolve`) or CMA-ES (:func:`evolve_cmaes`, each run's mean at the seed:
  the intact genome, or the ``r % K``-th of a damage's K repertoire elites for run r)."""
  if ev.cfg.recovery_method == "ga":
    return evolve(ev, scenarios, keys, baseline=baseline, seed_genome=seed_genome, progress=progress,
                  checkpoints=checkpoints, should_stop=should_stop, restarts=restarts)
  s, r = keys.shape
  means = None
  if seed_genome is not None:
    seed = np.asarray(seed_genome, np.float32)
    means = np.broadcast_to(seed, (s, r, seed.size)) if seed.ndim == 1 else seed[:, np.arange(r) % seed.shape[1]]
  return evolve_cmaes(ev, scenarios, keys, baseline=baseline, means=means, progress=progress,
                      checkpoints=checkpoints, should_stop=should_stop)


def search_text(cfg: Config) -> str:
  """A damaged body's search and budget in words, for tables."""
  if cfg.recovery_method == "cmaes":
    p = cmaes_params(cfg)
    return (f"CMA-ES, {p.lam} samples x {cmaes_generations(cfg)} generations (the GA's "
            f"{cfg.population + cfg.generations * cfg.ga.offspring:,} evaluations per run)")
  return f"the paper's GA, population {cfg.population}, {cfg.generations} generations"
