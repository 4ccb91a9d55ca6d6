"""A behaviour repertoire (Intelligent Trial and Error, Cully et al. 2015) and recovery from it.

MAP-Elites over a grid of each foot's **duty factor** (the fraction of control steps the
foot is down; one dimension per foot of the robot's description), performance = distance
along +X on the intact body. Each iteration varies elites drawn uniformly from the filled
cells (the GA's mutation, or Iso+LineDD: ``RepertoireConfig.variation``) and simulates the
whole batch in one call of the experiment's evaluator (batched MJX, or the C MuJoCo pool).
Recovery from the repertoire simulates every elite on the damaged body in one batched
rollout and keeps the one with the best paper recovery fitness (smallest summed 100-point
distance to the intact baseline); the GA can refine from the top elites
(``recovery_init="repertoire"``).

A grid archive of our own, not QDax's: QDax 0.3 pulls in brax, jumanji and
tensorflow-probability and their own JAX pins for what is here about forty lines
(``insert`` is its ``MapElitesRepertoire.add``: one best genome per cell).
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_recover.config.parts import RepertoireConfig
from mjx_recover.sim import damage as dmg
from mjx_recover.sim import episode
from mjx_recover.evolution import fitness as fit
from mjx_recover.evolution import ga
from mjx_recover.evolution.evolve import Interrupted
from mjx_recover.storage import checkpoint as ck
from mjx_recover.sim import rollout as ro


class Archive(NamedTuple):
  """One elite per cell; empty cells have fitness -inf.

  Attributes:
    genomes: (C, G), C = bins ** D.
    fitness: (C,) distance along +X of each elite.
    descriptors: (C, D) each elite's duty factors.
  """

  genomes: jax.Array
  fitness: jax.Array
  descriptors: jax.Array

  @property
  def filled(self) -> jax.Array:
    return jnp.isfinite(self.fitness)


def empty(cells: int, genome_size: int, dims: int) -> Archive:
  return Archive(jnp.zeros((cells, genome_size), jnp.float32), jnp.full((cells,), -jnp.inf, jnp.float32),
                 jnp.zeros((cells, dims), jnp.float32))


def duty_factors(touch: jax.Array) -> jax.Array:
  """(..., F) fraction of control steps each foot is down, from (..., T, F) touch."""
  return jnp.mean(jnp.asarray(touch, jnp.float32), axis=-2)


def cell_index(descriptors: jax.Array, bins: int) -> jax.Array:
  """(...,) flat cell of (..., D) descriptors in [0, 1] (1 falls in the last bin)."""
  coords = jnp.clip(jnp.floor(descriptors * bins).astype(jnp.int32), 0, bins - 1)
  return jnp.ravel_multi_index(tuple(jnp.moveaxis(coords, -1, 0)), (bins,) * descriptors.shape[-1],
                               mode="clip")


@ga.small_jit
def _insert(archive: Archive, genomes, fitness, descriptors, cells) -> Archive:
  n, c = fitness.shape[0], archive.fitness.shape[0]
  fitness = jnp.where(jnp.isfinite(fitness), fitness, -jnp.inf)
  best = jax.ops.segment_max(fitness, cells, num_segments=c)
  # The first candidate reaching its cell's best is that cell's winner.
  cand = jnp.where((fitness >= best[cells]) & jnp.isfinite(fitness), n - jnp.arange(n), 0)
  winner = n - jax.ops.segment_max(cand, cells, num_segments=c)
  better = (winner < n) & (best > archive.fitness)
  w = jnp.minimum(winner, n - 1)
  return Archive(jnp.where(better[:, None], genomes[w], archive.genomes),
                 jnp.where(better, best, archive.fitness),
                 jnp.where(better[:, None], descriptors[w], archive.descriptors))


def insert(archive: Archive, genomes, fitness, descriptors, bins: int) -> Archive:
  """``archive`` with each candidate (N, G) put in its cell where it beats the elite there
  (of several candidates for one cell, the best; non-finite fitness never enters)."""
  descriptors = jnp.asarray(descriptors, jnp.float32)
  return _insert(archive, jnp.asarray(genomes, jnp.float32), jnp.asarray(fitness, jnp.float32),
                 descriptors, cell_index(descriptors, bins))


@functools.partial(ga.small_jit, static_argnames=("n", "gcfg", "rcfg"))
def offspring(key: jax.Array, archive: Archive, n: int, params: ga.GAParams, gcfg: ga.GAConfig,
              rcfg: RepertoireConfig = RepertoireConfig()) -> jax.Array:
  """(n, G) children of elites drawn uniformly from the filled cells, by ``rcfg.variation``:
  the GA's mutation of one elite, Iso+LineDD of two (clipped to the genome range as the
  GA's mutation is, when ``gcfg.clip``), or the first ``n // 2`` by the one and the rest
  by the other ("mixed")."""
  k_pick, k_mut = jax.random.split(key)
  p = archive.filled / jnp.maximum(archive.filled.sum(), 1)
  cells = archive.fitness.shape[0]
  parents = archive.genomes[jax.random.choice(k_pick, cells, (n,), p=p)]
  mutated = {"mutation": n, "mixed": n // 2}.get(rcfg.variation, 0)  # children by the GA's mutation
  if mutated == n:
    return jax.vmap(lambda k, g: ga.mutate(k, g, params, gcfg))(jax.random.split(k_mut, n), parents)
  k_other, k_iso, k_line, k_mix = jax.random.split(k_mut, 4)
  x = parents[mutated:]
  y = archive.genomes[jax.random.choice(k_other, cells, (n - mutated,), p=p)]
  line = rcfg.line_sigma * jax.random.normal(k_line, (n - mutated, 1))
  out = x + rcfg.iso_sigma * jax.random.normal(k_iso, x.shape) + line * (y - x)
  out = jnp.clip(out, gcfg.init_low, gcfg.init_high) if gcfg.clip else out
  if not mutated:
    return out
  first = jax.vmap(lambda k, g: ga.mutate(k, g, params, gcfg))(jax.random.split(k_mix, mutated), parents[:mutated])
  return jnp.concatenate([first, out])


class RepertoireResult(NamedTuple):
  """A MAP-Elites build: for :func:`build` one archive; for :func:`build_many` one per
  body and run, with a leading (S, R) on every array of ``archive``, ``coverage`` and
  ``best``.

  Attributes:
    archive: host arrays.
    coverage: (iterations + 1,) filled share of the cells after each iteration.
    best: (iterations + 1,) best distance after each iteration.
    rollouts: genomes simulated per archive.
    wall_s: the build's wall time.
    resumed_from: the iteration a checkpoint resumed it from (0: none).
  """

  archive: Archive
  coverage: np.ndarray
  best: np.ndarray
  rollouts: int
  wall_s: float
  resumed_from: int = 0


def build(robot, cfg, rcfg: RepertoireConfig, evaluator, progress=None, check_stop=None,
          checkpoints=None) -> RepertoireResult:
  """MAP-Elites on the intact body with ``evaluator`` (any kind: only ``simulate`` is used).

  Its own key stream (3). ``check_stop()``, if given, is called before each iteration
  (it raises to stop). ``checkpoints``
  (:class:`mjx_recover.storage.checkpoint.Checkpoints`), if given, holds the archive
  every ``checkpoints.every`` iterations and after the last; a build that finds one
  continues from it, to the same archive as one never stopped.
  """
  key = jax.random.fold_in(jax.random.key(cfg.seed), 3)[None, None]  # stream 3: the repertoire
  res = build_many(robot, cfg, rcfg, evaluator, dmg.stack([dmg.scenario(robot, dmg.INTACT)]), key,
                   progress=progress, check_stop=check_stop, checkpoints=checkpoints)
  one = lambda a: np.asarray(a)[0, 0]  # noqa: E731
  return res._replace(archive=jax.tree.map(one, res.archive), coverage=one(res.coverage), best=one(res.best))


def build_many(robot, cfg, rcfg: RepertoireConfig, evaluator, scenarios: dmg.Scenario, keys: jax.Array,
               starts: int = 1, progress=None, check_stop=None, checkpoints=None,
               seeds: np.ndarray | None = None, upright: bool = False) -> RepertoireResult:
  """MAP-Elites on each of S bodies, R independent archives each (``keys`` (S, R)), every
  archive's batch of every iteration in one call of ``evaluator.simulate``.

  ``scenarios`` (S x starts, damage-major; :func:`mjx_recover.evolution.starts.start_scenarios`)
  are the poses each genome is scored from. Performance: the mean distance along +X over
  them; descriptors: each foot's mean duty factor (a lost foot's is 0, so its dimension
  holds one bin). ``progress(done, total, coverage, best)`` gets the mean coverage and
  the best performance over all archives; stop and checkpoints as :func:`build` (a
  checkpoint of one archive holds unbatched arrays, as :func:`build` always has).
  ``seeds`` (G,) or (S, K, G), K <= ``rcfg.batch``: genomes that take the first slots of
  the first iteration's batch of every archive of that body (the rest stay random), so
  the archives start from them within the same evaluations. ``upright``: performance is the
  distance until the torso first turns upside down, less 100 m if it does
  (:func:`mjx_recover.evolution.fitness.distance_x`)."""
  dims = robot.num_feet
  gcfg, params = cfg.ga, cfg.ga_params
  s, r = keys.shape
  # Every archive's scenarios, archive-major then start: (S * R * starts).
  order = np.array([i * starts + k for i in range(s) for _ in range(r) for k in range(starts)])
  sc = jax.tree.map(lambda a: a[order], scenarios)
  keys = keys.reshape(s * r)
  archive = jax.vmap(lambda _: empty(rcfg.bins ** dims, gcfg.genome_size, dims))(keys)
  total = rcfg.iterations + 1
  coverage, best = [], []  # per iteration, (S * R,) each
  done = 0
  single = s * r == 1  # a checkpoint of one archive: unbatched arrays
  flat = (lambda a: np.asarray(a)[0]) if single else np.asarray
  if checkpoints is not None:
    zeros = np.zeros(total) if single else np.zeros((total, s * r))
    like = ck.RepertoireSnapshot(0, *jax.tree.map(flat, archive), flat(jax.random.key_data(keys)), zeros, zeros, 0)
    snap = checkpoints.latest(like)
    if snap is not None:
      done = snap.generation
      lift = (lambda a: jnp.asarray(a)[None]) if single else jnp.asarray
      archive = Archive(lift(snap.genomes), lift(snap.fitness), lift(snap.descriptors))
      keys = jax.random.wrap_key_data(lift(snap.key_data))
      hist = [np.asarray(h).reshape(total, s * r)[:done] for h in (snap.coverage, snap.best)]
      coverage, best = list(hist[0]), list(hist[1])

  def save(iterations):  # the archives, keys and history after ``iterations``
    history = [np.pad(np.asarray(h, np.float64).reshape(-1, s * r), ((0, total - len(h)), (0, 0)))
               for h in (coverage, best)]
    if single:
      history = [h[:, 0] for h in history]
    checkpoints.save(ck.RepertoireSnapshot(iterations, *jax.tree.map(flat, archive),
                                           flat(jax.random.key_data(keys)), *history, rcfg.batch * iterations))

  split = jax.vmap(jax.random.split)
  uniform = jax.vmap(lambda k: jax.random.uniform(k, (rcfg.batch, gcfg.genome_size), minval=gcfg.init_low,
                                                  maxval=gcfg.init_high))
  children = jax.vmap(lambda k, a: offspring(k, a, rcfg.batch, params, gcfg, rcfg))
  insert_all = jax.vmap(lambda a, g, f, d: insert(a, g, f, d, rcfg.bins))
  per_start = lambda a: np.asarray(a).reshape((s * r, starts) + np.shape(a)[1:]).mean(1)  # noqa: E731
  t = time.perf_counter()
  for it in range(done, total):
    if check_stop is not None:
      try:
        check_stop()
      except Interrupted:
        if checkpoints is None or not it:
          raise
        if it not in checkpoints.steps():
          save(it)
        raise Interrupted(it, total, unit="iteration") from None
    pair = split(keys)
    keys, k = pair[:, 0], pair[:, 1]
    genomes = children(k, archive) if it else uniform(k)
    if it == 0 and seeds is not None:  # each body's seeds lead the first batch of its R archives
      genomes = ga.place_seeds(genomes.reshape(s, r, *genomes.shape[1:]), seeds).reshape(genomes.shape)
    traj = evaluator.simulate(sc, np.repeat(np.asarray(genomes), starts, axis=0))
    distance = per_start(np.where(traj.finite, episode.distance_x(traj, upright), -np.inf))
    archive = insert_all(archive, genomes, distance, per_start(duty_factors(traj.touch)))
    coverage.append(np.asarray(archive.filled.mean(axis=1), np.float64))
    best.append(np.asarray(archive.fitness.max(axis=1), np.float64))
    if progress is not None:
      progress(it + 1, total, float(np.mean(coverage[-1])), float(np.max(best[-1])))
    if checkpoints is not None and ((it + 1) % checkpoints.every == 0 or it + 1 == total):
      save(it + 1)
  shape = lambda a: np.asarray(a).reshape((s, r) + np.shape(a)[1:])  # noqa: E731
  history = lambda h: np.stack(h, axis=-1).reshape(s, r, total)  # noqa: E731
  return RepertoireResult(jax.tree.map(shape, archive), history(coverage), history(best),
                          rcfg.batch * (rcfg.iterations + 1), time.perf_counter() - t, done)


class RepertoireRecovery(NamedTuple):
  """The best elite of the repertoire for each damage, by the paper's recovery fitness.

  Attributes:
    genomes: (S, G) chosen elite per damage.
    error: (S,) its summed 100-point distance to the intact baseline (m).
    trajectory: its trajectory on the damaged body, (S, ...) host arrays.
    ranked: (S, E) elite indices (into the filled elites), best first.
    wall_s: the wall time of the one batched evaluation (compilation included).
  """

  genomes: np.ndarray
  error: np.ndarray
  trajectory: ro.Trajectory
  ranked: np.ndarray
  wall_s: float

  @property
  def distance_x(self) -> np.ndarray:
    return self.trajectory.displacement[..., 0]


def elites(archive: Archive) -> np.ndarray:
  """(E, G) the filled cells' genomes."""
  return np.asarray(archive.genomes)[np.isfinite(np.asarray(archive.fitness))]


def recover(robot, intact, archive: Archive, damages: list, evaluator) -> RepertoireRecovery:
  """Every elite on every damaged body in one batched rollout; the best per damage."""
  t = time.perf_counter()
  genomes, traj = _on_every_body(robot, archive, damages, evaluator)
  s = len(damages)
  error = np.asarray(jax.vmap(fit.trajectory_error, in_axes=(0, None))(traj, jnp.asarray(intact.baseline_xy)))
  error = np.where(np.isfinite(error), error, np.inf)
  ranked = np.argsort(error, axis=1, kind="stable")
  pick = ranked[:, 0]
  chosen = jax.tree.map(lambda a: a[np.arange(s), pick], traj)
  return RepertoireRecovery(genomes[pick], error[np.arange(s), pick], chosen, ranked,
                            time.perf_counter() - t)


def _on_every_body(robot, archive: Archive, damages: list, evaluator) -> tuple[np.ndarray, ro.Trajectory]:
  """The filled elites (E, G) and their trajectories (S, E, ...) on every damaged body,
  in one batched rollout."""
  genomes = elites(archive)
  if not len(genomes):
    raise ValueError("the repertoire has no elites")
  sc = dmg.stack([dmg.scenario(robot, d) for d in damages])
  return genomes, evaluator.simulate(sc, np.broadcast_to(genomes, (len(damages),) + genomes.shape))


def ranked_by_distance(robot, archive: Archive, damages: list, evaluator) -> np.ndarray:
  """(S, E) the filled elites' indices on each damaged body, farthest along +X first
  (one batched rollout of every elite on every body; a non-finite one last)."""
  _, traj = _on_every_body(robot, archive, damages, evaluator)
  distance = np.where(np.asarray(traj.finite), np.asarray(traj.displacement[..., 0]), -np.inf)
  return np.argsort(-distance, axis=1, kind="stable")


def seeds(archive: Archive, ranked: np.ndarray, k: int) -> np.ndarray:
  """(S, k) top-k elites per damage, for a GA that refines from them."""
  genomes = elites(archive)
  top = ranked[:, :k]
  return genomes[top]


def save(path, result: RepertoireResult, rcfg: RepertoireConfig) -> None:
  from mjx_recover.storage import results as rs
  a = result.archive
  rs.write_npz(path, genomes=a.genomes, fitness=a.fitness, descriptors=a.descriptors,
               coverage=result.coverage, best=result.best, bins=np.int32(rcfg.bins))


def load(path) -> tuple[Archive, int]:
  """The archive of a saved ``repertoire.npz`` and its bins per dimension."""
  try:
    raw = np.load(path)
    return Archive(raw["genomes"], raw["fitness"], raw["descriptors"]), int(raw["bins"])
  except (OSError, KeyError, ValueError) as e:
    raise ValueError(f"no readable repertoire at {path} ({e})") from None
