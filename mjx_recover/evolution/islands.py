"""Recovery's budget split (``cfg.islands``): a run of a harder damage keeps the best of
several independent searches.

All the searches of an experiment run as one stack (:func:`slots`): every damage once, in
the order given and with its runs' own keys, so a damage without islands searches exactly
as it would without any; then the further searches ("islands") of the damages that have
them, their keys the run's folded with the island's number (:func:`keys`). When the
searches end, :func:`keep_best` keeps, for each damage and run, the island whose kept
controller the search itself scored best, and folds the stack back to one search a damage.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_recover.config import Config
from mjx_recover.evolution import ga
from mjx_recover.evolution.evolve import EvolveResult
from mjx_recover.evolution.ga import Stats
from mjx_recover.sim import damage as dmg


class Slots(NamedTuple):
  """The stack of searches: ``owner`` (S',) the damage (an index into the damages) each
  search is for, ``island`` (S',) its number among that damage's (0: the run's own key)."""

  owner: np.ndarray
  island: np.ndarray

  @property
  def extra(self) -> bool:
    """Whether any damage has more than one search."""
    return bool(self.island.size and self.island.max() > 0)


def _joints(robot, damages: list) -> list:
  """The joint number of each damage (None for a damage of several joints)."""
  return [getattr(dmg.joint_of(robot, d), "number", None) for d in damages]


def slots(robot, cfg: Config, damages: list) -> Slots:
  """Every damage's search once, in order, then each damage's further islands."""
  joints = _joints(robot, damages)
  extra = [(i, n) for i, j in enumerate(joints) for n in range(1, cfg.searches_per_run(j))]
  owner = np.array(list(range(len(damages))) + [i for i, _ in extra], np.int64)
  island = np.array([0] * len(damages) + [n for _, n in extra], np.int64)
  return Slots(owner, island)


def check(robot, cfg: Config, damages: list) -> None:
  """Refuses islands for a joint none of ``damages`` is on (one line)."""
  missing = [j for j, _ in cfg.islands if j not in _joints(robot, damages)]
  if missing:
    raise ValueError(f"--islands names joint {', '.join(map(str, missing))}, which this run does not recover "
                     f"(it recovers {', '.join(d.name for d in damages)})")


def keys(run_keys: jax.Array, s: Slots) -> jax.Array:
  """(S', R) the searches' keys from the runs' (S, R): island 0 the run's own, island n
  the run's folded with n."""
  first = run_keys.shape[0]
  if not s.extra:
    return run_keys
  more = run_keys[s.owner[first:]]
  folded = jax.vmap(lambda row, n: jax.vmap(lambda k: jax.random.fold_in(k, n))(row))(
      more, jnp.asarray(s.island[first:], jnp.uint32))
  return jnp.concatenate([run_keys, folded])


def scores(res: EvolveResult, method: str) -> np.ndarray:
  """(S', R) what each search scored the controller it keeps (higher is better): the
  GA's and CMA-ES's fitness, MAP-Elites' best distance or, with a final choice, the kept
  elite's mean over the final starts."""
  if method != "map-elites":
    return ga.best_of(res.states)[1]
  if res.final is not None:
    return np.asarray(res.final["final_distance_x"]).mean(-1).max(-1)
  return np.asarray(res.history.best[-1])


def keep_best(s: Slots, genomes: np.ndarray, res: EvolveResult, method: str
              ) -> tuple[np.ndarray, EvolveResult, np.ndarray, dict]:
  """Folds the stack back: for each damage and run the island the search scored best
  (ties: the lower island). Returns the kept genomes (S, R, G), the search's result with
  every per-run array (states, history, initial fitness, final record) taken from those
  islands (its env-steps and times the whole stack's), which island each run kept (S, R),
  and what the choice was made from (empty without islands): ``island_genomes`` (S', R, G)
  every search's controller, ``island_score`` (S', R) its score, ``island_damage`` and
  ``island_number`` (S',) whose search it was."""
  first = np.count_nonzero(s.island == 0)
  if not s.extra:
    return genomes, res, np.zeros(genomes.shape[:2], np.int64), {}
  score = scores(res, method)
  score = np.where(np.isfinite(score), score, -np.inf)
  record = {"island_genomes": np.asarray(genomes), "island_score": score, "island_damage": s.owner,
            "island_number": s.island}
  r = genomes.shape[1]
  chosen = np.empty((first, r), np.int64)
  for i in range(first):
    mine = np.flatnonzero(s.owner == i)  # island 0 first
    chosen[i] = mine[np.argmax(score[mine], axis=0)]
  runs = np.broadcast_to(np.arange(r), chosen.shape)

  def pick(x, axis=0):
    """x with axes (..., S', R, ...) from ``axis``: the chosen searches' rows."""
    if x is None:
      return None
    if axis == 0:
      return x[chosen, runs]
    xp = jnp if isinstance(x, jax.Array) else np
    out = xp.moveaxis(xp.asarray(x), (axis, axis + 1), (0, 1))[chosen, runs]
    return xp.moveaxis(out, (0, 1), (axis, axis + 1))

  states = None if res.states is None else jax.tree.map(pick, res.states)
  history = Stats(*(pick(getattr(res.history, k), 1) for k in Stats._fields))
  final = None if res.final is None else {k: pick(v) for k, v in res.final.items()}
  res = res._replace(states=states, history=history, initial_fitness=pick(res.initial_fitness), final=final)
  return pick(genomes), res, s.island[chosen], record
