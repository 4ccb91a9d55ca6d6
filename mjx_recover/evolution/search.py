"""A damaged body's search (recovery, upper bound): the paper's GA, CMA-ES or MAP-Elites.

:func:`search_damaged` runs the one ``cfg.recovery_method`` names and returns every run's
best controller: the GA, CMA-ES, or MAP-Elites for distance (:func:`map_elites_damaged`:
one archive per run, the repertoire's grid, :mod:`mjx_recover.evolution.repertoire`). CMA-ES
(:mod:`mjx_recover.evolution.cmaes`) runs here with the GA's evaluations per run and the
GA loop's progress, checkpoints and stop: lambda is the GA's offspring per generation,
for as many generations as score the GA's initial population and its generations. With
``cfg.cmaes_restarts`` each run first makes ``restarts + 1`` tries of
``cfg.cmaes_restart_generations`` generations from fresh distributions and then
continues the best of them: a run that starts in a poor basin gets other chances within
the same evaluations.
"""

from __future__ import annotations

import math
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from mjx_recover.config import Config
from mjx_recover.evolution import cmaes, ga
from mjx_recover.evolution import repertoire as rp
from mjx_recover.evolution.evolve import EvolveResult, Interrupted, Progress, chunk_length, evolve, generation_batch
from mjx_recover.evolution.ga import Stats
from mjx_recover.sim import damage as dmg
from mjx_recover.sim import episode

# CMA-ES's initial step size, in genome units (the genome range is [-1, 1]).
CMAES_SIGMA0 = 0.5


def cmaes_params(cfg: Config) -> cmaes.CMAParams:
  """CMA-ES that scores what the GA scores each generation: lambda = its offspring."""
  return cmaes.CMAParams(n=cfg.ga.genome_size, lam=cfg.ga.offspring, low=cfg.ga.init_low,
                         high=cfg.ga.init_high, sigma0=CMAES_SIGMA0)


def damaged_generations(cfg: Config) -> int:
  """Generations (MAP-Elites: iterations) of a damaged body's search."""
  return {"cmaes": cfg.cmaes_generations, "map-elites": cfg.repertoire.iterations + 1}.get(
      cfg.recovery_method, cfg.generations)


def search_batch(cfg: Config, scenarios: int, runs: int) -> int:
  """Rollouts a damaged body's search scores at a time, over every scenario and run."""
  if cfg.recovery_method == "map-elites":
    return scenarios * runs * cfg.starts * cfg.repertoire.batch
  return generation_batch(cfg, scenarios, runs)


def seed_slots(cfg: Config) -> int:
  """How many seeds a damaged body's search starts from: as many as the GA keeps (P // 2;
  CMA-ES, which takes the GA's settings, starts run r at the (r mod that)-th), or
  MAP-Elites' first batch."""
  return cfg.repertoire.batch if cfg.recovery_method == "map-elites" else cfg.population // 2


def reselect(ev, finals: dmg.Scenario, archive: rp.Archive, count: int,
             upright: bool = False) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
  """(S, R, G): of each archive's ``count`` best elites (``archive`` (S, R, C, ...)), the
  one with the best mean performance (distance along +X, ``upright`` as the search's)
  over the scenarios ``finals`` (S x starts, damage-major), all simulated in one call; an
  elite that leaves the finite state is worth -inf there, an empty cell is never kept.
  Also returns how many rollouts that call simulated, and what the choice was made from:
  the candidates (S, R, k, G), best by the search's fitness first, and each one's
  performance from every start (S, R, k, starts), the body's own start first (-inf
  throughout for an empty cell)."""
  fitness, stored = np.asarray(archive.fitness), np.asarray(archive.genomes)
  s, r, c = fitness.shape
  k = min(count, c)
  top = np.argsort(-fitness, axis=-1, kind="stable")[..., :k]  # (S, R, k), best first
  candidates = np.take_along_axis(stored, top[..., None], -2)  # (S, R, k, G)
  starts = jax.tree.leaves(finals)[0].shape[0] // s
  traj = ev.simulate(finals, np.repeat(candidates.reshape(s, r * k, -1), starts, axis=0))
  distance = np.where(traj.finite, episode.distance_x(traj, upright), -np.inf)
  per_start = np.moveaxis(distance.reshape(s, starts, r, k), 1, -1)  # (S, R, k, starts)
  per_start = np.where(np.isfinite(np.take_along_axis(fitness, top, -1))[..., None], per_start, -np.inf)
  picked = np.take_along_axis(candidates, np.argmax(per_start.mean(-1), -1)[..., None, None], -2)[..., 0, :]
  return picked, s * starts * r * k, candidates, per_start.astype(np.float32)


def search_evaluations(cfg: Config) -> int:
  """Genomes one run of a damaged body's search scores (MAP-Elites: one archive's build)."""
  r = cfg.repertoire
  return r.batch * (r.iterations + 1) if cfg.recovery_method == "map-elites" else cfg.evaluations_per_run


def search_text(cfg: Config) -> str:
  """A damaged body's search and budget in words, for tables (a recovery's budget split too)."""
  split = "".join(f"; each run of joint {j} the best of {k} such searches ({k}x the evaluations)"
                  for j, k in cfg.islands)
  return _one_search_text(cfg) + split


def _one_search_text(cfg: Config) -> str:
  """One search of a damaged body and its budget in words."""
  if cfg.recovery_method == "cmaes":
    tries = (f", the best of {cfg.cmaes_restarts + 1} tries of {cfg.cmaes_restart_generations} generations "
             "continued" if cfg.cmaes_restarts else "")
    return (f"CMA-ES, {cmaes_params(cfg).lam} samples x {cfg.cmaes_generations} generations{tries} (the GA's "
            f"{cfg.evaluations_per_run:,} evaluations per run)")
  if cfg.recovery_method == "map-elites":
    r = cfg.repertoire
    how = {"iso-line": f", Iso+LineDD {r.iso_sigma:g}/{r.line_sigma:g}",
           "mixed": f", half the GA's mutation and half Iso+LineDD {r.iso_sigma:g}/{r.line_sigma:g}"}.get(r.variation, "")
    final = ""
    if r.final_elites > 1 or r.final_starts > 1:
      final = (f"; of each archive's {r.final_elites} best elites the one farthest on average from {r.final_starts} "
               f"starts, simulated afresh")
    return (f"MAP-Elites on the damaged body over the feet's duty factors ({r.bins} bins each{how}), {r.batch} "
            f"genomes x {r.iterations + 1} iterations ({search_evaluations(cfg):,} evaluations per run{final})")
  return f"the paper's GA, population {cfg.population}, {cfg.generations} generations"


def search_damaged(ev, scenarios: dmg.Scenario, keys: jax.Array, baseline=None, seed_genome=None,
                   progress=None, checkpoints=None, should_stop=None, restarts=None, finals=None
                   ) -> tuple[np.ndarray, EvolveResult]:
  """A damaged body's search by ``cfg.recovery_method``: every run's best controller
  (S, R, G) and the search's result. The paper's GA (:func:`evolve`), CMA-ES
  (:func:`evolve_cmaes`, each run's mean at the seed: the intact genome, or the
  ``r % K``-th of a damage's K repertoire elites for run r), both on ``ev``'s fitness; or
  MAP-Elites for distance (:func:`map_elites_damaged`, the seed in its first batch; no
  baseline). ``restarts`` are the GA's resampled start poses (None otherwise); ``finals``
  MAP-Elites' final scenarios (:func:`mjx_recover.evolution.starts.final_scenarios`)."""
  method = ev.cfg.recovery_method
  if method == "map-elites":
    return map_elites_damaged(ev, scenarios, keys, progress=progress, checkpoints=checkpoints,
                              should_stop=should_stop, seeds=seed_genome, finals=finals)
  if method == "ga":
    res = evolve(ev, scenarios, keys, baseline=baseline, seed_genome=seed_genome, progress=progress,
                 checkpoints=checkpoints, should_stop=should_stop, restarts=restarts)
  else:
    s, r = keys.shape
    means = None
    if seed_genome is not None:
      seed = np.asarray(seed_genome, np.float32)
      means = np.broadcast_to(seed, (s, r, seed.size)) if seed.ndim == 1 else seed[:, np.arange(r) % seed.shape[1]]
    res = evolve_cmaes(ev, scenarios, keys, baseline=baseline, means=means, progress=progress,
                       checkpoints=checkpoints, should_stop=should_stop)
  return ga.best_of(res.states)[0], res


def map_elites_damaged(ev, scenarios: dmg.Scenario, keys: jax.Array, progress=None, checkpoints=None,
                       should_stop=None, seeds=None, finals=None) -> tuple[np.ndarray, EvolveResult]:
  """MAP-Elites for distance along +X on each damaged body (``ev.cfg.repertoire``'s
  settings), one archive per run (``keys`` (S, R)), each genome scored by its mean over
  the ``cfg.starts`` start poses of ``scenarios`` (S x starts, damage-major); every
  archive's batch of an iteration in one simulation. Returns each archive's best elite (S, R, G) and the search as an
  :class:`EvolveResult` without GA states: history ``best`` the best distance after each
  iteration, ``mean`` the share of the cells filled. ``progress`` gets
  :class:`Progress` (fitness "archive"); stop and checkpoints as the GA's. ``seeds``
  (G,) or (S, K, G) take the first slots of the first batch (:func:`repertoire.build_many`).
  ``finals`` (S x final_starts, damage-major): each archive keeps, of its
  ``cfg.repertoire.final_elites`` best elites, the one that goes farthest on average from
  them (:func:`reselect`); None: the archive's best."""
  cfg = ev.cfg
  per_iteration = cfg.repertoire.batch * int(np.prod(keys.shape)) * cfg.starts * ev.physics_steps
  t0, restored = time.perf_counter(), []

  def report(done, total, coverage, best):
    if progress is not None:
      restored[:] = restored or [done - 1]  # iterations a checkpoint restored
      rate = (done - restored[0]) * per_iteration / max(time.perf_counter() - t0, 1e-9)
      progress(Progress(done, total, best, coverage, rate, 0, fitness="archive"))

  def check_stop():
    if should_stop is not None and should_stop():
      raise Interrupted(0, 0, during="MAP-Elites on the damaged bodies")

  built = rp.build_many(ev.robot, cfg, cfg.repertoire, ev, scenarios, keys, starts=cfg.starts, progress=report,
                        check_stop=check_stop, checkpoints=checkpoints, seeds=seeds, upright=cfg.upright)
  fitness = built.archive.fitness  # (S, R, C)
  t_final, final_steps, final = time.perf_counter(), 0, None
  if finals is None:
    genomes = np.take_along_axis(built.archive.genomes, np.argmax(fitness, -1)[..., None, None], -2)[..., 0, :]
  else:
    genomes, rollouts, candidates, per_start = reselect(ev, finals, built.archive, cfg.repertoire.final_elites,
                                                        cfg.upright)
    final_steps, final = rollouts * ev.physics_steps, {"final_genomes": candidates, "final_distance_x": per_start}
  history = Stats(best=np.moveaxis(built.best, -1, 0), mean=np.moveaxis(built.coverage, -1, 0),
                  diverged=np.zeros(built.best.shape[-1:] + built.best.shape[:-1], np.int32))
  steps = (cfg.repertoire.iterations + 1) * per_iteration + final_steps
  return genomes, EvolveResult(states=None, initial_fitness=None, history=history, compile_s=0.0,
                               run_s=built.wall_s + time.perf_counter() - t_final, env_steps=steps,
                               resumed_from=built.resumed_from, final=final)


_STATE = ("mean", "sigma", "cov", "path_c", "path_s", "best", "best_fitness")


def _snapshot(generation, states, kept, history, env_steps, baseline, generations):
  from mjx_recover.storage.checkpoint import CMASnapshot
  hist = {}
  for k, name in zip(Stats._fields, ("best", "mean_fitness", "diverged")):
    h = np.concatenate([getattr(x, k) for x in history])
    hist[name] = np.concatenate([h, np.zeros((generations - len(h),) + h.shape[1:], h.dtype)])
  fields = {}
  for prefix, st in (("", states), ("kept_", kept)):
    fields.update({prefix + ("best_genome" if k == "best" else k): getattr(st, k) for k in _STATE})
    fields[prefix + "steps"] = st.generation
    fields[prefix + "key_data"] = jax.random.key_data(st.key)
  return CMASnapshot(generation=generation, env_steps=env_steps, baseline=baseline, **fields, **hist)


def _like(p: cmaes.CMAParams, keys: jax.Array, baseline, generations: int):
  """The shapes and dtypes of a checkpoint of this CMA-ES."""
  from mjx_recover.storage.checkpoint import CMASnapshot
  s, r = keys.shape
  f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)  # noqa: E731
  state = {"mean": f32(s, r, p.n), "sigma": f32(s, r), "cov": f32(s, r, p.n, p.n), "path_c": f32(s, r, p.n),
           "path_s": f32(s, r, p.n), "best_genome": f32(s, r, p.n), "best_fitness": f32(s, r),
           "steps": jax.ShapeDtypeStruct((s, r), jnp.int32), "key_data": jax.eval_shape(jax.random.key_data, keys)}
  return CMASnapshot(generation=0, env_steps=0, best=f32(generations, s, r), mean_fitness=f32(generations, s, r),
                     diverged=jax.ShapeDtypeStruct((generations, s, r), jnp.int32),
                     baseline=None if baseline is None else f32(*baseline.shape),
                     **state, **{"kept_" + k: v for k, v in state.items()})


def _state(snap, prefix: str) -> cmaes.CMAState:
  """One of a checkpoint's two stacks of states (current, or ``kept_``: the best try)."""
  get = lambda k: jnp.asarray(getattr(snap, prefix + k))  # noqa: E731
  return cmaes.CMAState(mean=get("mean"), sigma=get("sigma"), cov=get("cov"), path_c=get("path_c"),
                        path_s=get("path_s"), generation=get("steps"),
                        best=get("best_genome"), best_fitness=get("best_fitness"),
                        key=jax.random.wrap_key_data(get("key_data")))


def _better(a: cmaes.CMAState, b: cmaes.CMAState) -> cmaes.CMAState:
  """Per run, whichever of two states has the better best fitness."""
  pick = a.best_fitness > b.best_fitness
  return jax.tree.map(lambda x, y: jnp.where(pick.reshape(pick.shape + (1,) * (x.ndim - pick.ndim)), x, y), a, b)


def evolve_cmaes(ev, scenarios: dmg.Scenario, keys: jax.Array, baseline=None, means=None,
                 progress: Optional[Callable[[Progress], None]] = None, checkpoints=None,
                 should_stop: Optional[Callable[[], bool]] = None) -> EvolveResult:
  """CMA-ES for every (scenario, run), with the GA's evaluations per run
  (:func:`cmaes_params`, ``cfg.cmaes_generations``) and ``cfg.cmaes_restarts``; host-side
  driver with :func:`evolve`'s progress, checkpoints and stop.

  Each generation's rollouts run between two small programs (ask, tell), on either
  evaluator.

  Args:
    means: (S, R, G) each run's (and each try's) initial mean (None: uniform in the
      genome range).
    The others as :func:`evolve`'s.

  Returns:
    An :class:`EvolveResult` whose ``states`` hold the best genome of every run as a
    population of one (so :func:`ga.best_of` reads both), ``history.best`` the best
    fitness so far (over the run's tries) after each generation and ``initial_fitness``
    (S, R, 1) the first generation's best.
  """
  cfg = ev.cfg
  p, generations = cmaes_params(cfg), cfg.cmaes_generations
  tries, per_try = cfg.cmaes_restarts + 1, cfg.cmaes_restart_generations
  sc = ev.place(jax.tree.map(jnp.asarray, scenarios))
  base = None if baseline is None else ev.place(jnp.asarray(baseline, jnp.float32))
  keys = ev.place(keys)
  s, r = keys.shape
  length = chunk_length(math.gcd(generations, per_try) if tries > 1 else generations, cfg.chunk)
  per_gen_steps = s * r * cfg.starts * p.lam * ev.physics_steps
  vmap2 = lambda fn: jax.vmap(jax.vmap(fn))  # noqa: E731
  ask_all = vmap2(lambda st: cmaes.ask(st, p))
  tell_all = vmap2(lambda st, x, f: cmaes.tell(st, x, f, p))
  m = None if means is None else ev.place(jnp.asarray(means, jnp.float32))
  fresh = jax.jit(vmap2(lambda k, mean: cmaes.init(k, p, mean)))  # mean None: uniform

  def start(t: int) -> cmaes.CMAState:
    """Every run's try ``t`` (0: the run's own key; later tries fold in their number)."""
    k = keys if t == 0 else jax.vmap(jax.vmap(lambda key: jax.random.fold_in(key, t)))(keys)
    return fresh(k, m)

  def told(states, x, f):
    f = ga.sanitize(f)
    finite = jnp.isfinite(f)
    mean = jnp.sum(jnp.where(finite, f, 0.0), -1) / jnp.maximum(jnp.sum(finite, -1), 1)
    states = tell_all(states, x, f)
    return states, Stats(best=states.best_fitness, mean=mean, diverged=jnp.sum(~finite, -1).astype(jnp.int32))

  # CMA-ES keeps XLA's default compilation: without LLVM's optimisation its float
  # arithmetic (the covariance update) rounds otherwise, and its runs would change.
  ask_j, told_j = ev.jit(ask_all), ev.jit(told)

  def advance(states, n):
    """``n`` generations: ask, the evaluator's rollouts, tell."""
    stats = []
    for _ in range(n):
      x, states = ask_j(states)
      states, st = told_j(states, x, jnp.asarray(ev._fitness(sc, base, x), jnp.float32))
      stats.append(st)  # read after the chunk: the device runs ahead of the host
    stats = [jax.tree.map(np.asarray, st) for st in stats]
    return states, Stats(*(np.stack([getattr(t, k) for t in stats]) for k in Stats._fields))

  restored = None
  if checkpoints is not None:
    restored = checkpoints.latest(_like(p, keys, base, generations), sharding=ev.replicated)
    if restored is not None and restored.generation % length:
      raise ValueError(f"checkpoint at generation {restored.generation} does not fall on a chunk "
                       f"boundary of {length}; resume with the chunk it was written with")
  t_run = time.perf_counter()
  if restored is None:
    states = start(0)
    kept = states  # the best try so far: try 0's start scores -inf
    history, env_steps, done = [], 0, 0
  else:
    if base is not None and not np.array_equal(np.asarray(restored.baseline), np.asarray(base)):
      from mjx_recover.storage.checkpoint import CheckpointError
      raise CheckpointError(f"the checkpoint in {checkpoints.path} was evolved against another intact "
                            "baseline trajectory than this run's")
    states, kept = ev.place(_state(restored, "")), ev.place(_state(restored, "kept_"))
    done, env_steps = restored.generation, restored.env_steps
    history = [Stats(*(np.asarray(getattr(restored, k))[:done] for k in ("best", "mean_fitness", "diverged")))]
  compile_before = ev.compile_s
  ev.prepare_rollouts(sc, r * p.lam)  # every generation's batch: one rollout program

  def save():
    checkpoints.save(_snapshot(done, states, kept, history, env_steps, base, generations))

  saved_at = done
  while done < generations:
    if should_stop is not None and should_stop():
      if checkpoints is not None and saved_at != done:
        save()
      raise Interrupted(done if checkpoints is not None else 0, generations)
    t = time.perf_counter()
    states, stats = advance(states, length)
    stats = stats._replace(best=np.maximum(stats.best, np.asarray(kept.best_fitness)))  # over the run's tries
    history.append(stats)
    done += length
    env_steps += per_gen_steps * length
    if tries > 1 and done % per_try == 0 and done <= tries * per_try:  # a try ends
      kept = _better(states, kept)
      states = start(done // per_try) if done < tries * per_try else kept
    if checkpoints is not None and (done - saved_at >= checkpoints.every or done == generations):
      save()
      saved_at = done
    if progress is not None:
      dt = time.perf_counter() - t
      progress(Progress(generation=done, generations=generations, best=float(np.max(stats.best[-1])),
                        mean=float(np.mean(stats.mean[-1])), steps_per_s=per_gen_steps * length / dt,
                        diverged=int(stats.diverged.sum()), fitness=ev.kind))
  compile_s = ev.compile_s - compile_before
  run_s = time.perf_counter() - t_run - compile_s
  hist = Stats(*(np.concatenate([getattr(h, name) for h in history]) for name in Stats._fields))
  final = _better(states, kept)
  best = ga.GAState(population=final.best[..., None, :], fitness=final.best_fitness[..., None], key=final.key)
  return EvolveResult(states=best, initial_fitness=hist.best[0][..., None], history=hist, compile_s=compile_s,
                      run_s=run_s, env_steps=env_steps, resumed_from=0 if restored is None else restored.generation)
