"""Recovery's budget split (mjx_recover.evolution.islands) on made-up search results: which
search each run keeps, and that every per-run array is folded back to it."""

import jax
import numpy as np

from mjx_recover.config import Config
from mjx_recover.evolution import islands
from mjx_recover.evolution.evolve import EvolveResult
from mjx_recover.evolution.ga import GAState, Stats, run_keys
from mjx_recover.sim import damage as dmg


def test_slots_put_every_damage_first_then_the_further_searches(robot):
  damages = [dmg.parse(d, robot) for d in ("1", "5", "2")]
  s = islands.slots(robot, Config(islands=((2, 2), (1, 3))), damages)
  np.testing.assert_array_equal(s.owner, [0, 1, 2, 0, 0, 2])
  np.testing.assert_array_equal(s.island, [0, 0, 0, 1, 2, 1])
  keys = run_keys(0, 3, 2, stream=1)
  stacked = islands.keys(keys, s)
  data = np.asarray(jax.random.key_data(stacked))
  np.testing.assert_array_equal(data[:3], np.asarray(jax.random.key_data(keys)))  # the runs' own keys
  assert len({tuple(k.ravel()) for k in data.reshape(-1, *data.shape[2:])}) == 12  # every search its own


def test_map_elites_keeps_the_island_whose_final_choice_goes_farthest():
  """With a final choice, an island's score is its kept elite's mean over the final starts,
  not the archive's best as scored: run 0 keeps island 1 (mean 3.0 against 2.5, though its
  archive's best scored less), run 1 island 0."""
  s = islands.Slots(owner=np.array([0, 0]), island=np.array([0, 1]))
  per_start = np.array([[[[2.0, 3.0], [9.0, -4.0]], [[5.0, 5.0], [1.0, 1.0]]],  # island 0: (R, k, starts)
                        [[[3.0, 3.0], [0.0, 0.0]], [[1.0, 2.0], [0.0, 0.0]]]])  # island 1
  genomes = np.arange(2 * 2 * 3, dtype=np.float32).reshape(2, 2, 3)
  best = np.array([[[9.0, 5.0], [4.0, 2.0]]])  # (iterations 1, S', R)
  history = Stats(best=best, mean=best / 10, diverged=np.zeros_like(best, np.int32))
  res = EvolveResult(states=None, initial_fitness=None, history=history, compile_s=0.0, run_s=1.0, env_steps=7,
                     final={"final_genomes": np.zeros((2, 2, 2, 3)), "final_distance_x": per_start})
  kept, folded, island, record = islands.keep_best(s, genomes, res, "map-elites")
  np.testing.assert_array_equal(island, [[1, 0]])
  np.testing.assert_array_equal(kept, [[genomes[1, 0], genomes[0, 1]]])
  np.testing.assert_array_equal(folded.history.best, [[[4.0, 5.0]]])
  np.testing.assert_array_equal(folded.final["final_distance_x"], [[per_start[1, 0], per_start[0, 1]]])
  np.testing.assert_array_equal(record["island_score"], [[2.5, 5.0], [3.0, 1.5]])
  assert folded.env_steps == 7


def test_the_ga_keeps_the_fitter_island_and_its_population():
  s = islands.Slots(owner=np.array([0, 1, 0]), island=np.array([0, 0, 1]))
  fitness = np.array([[[-3.0, -1.0]], [[-2.0, -2.5]], [[-0.5, -4.0]]])  # (S', R 1, P 2)
  population = np.arange(3 * 1 * 2 * 4, dtype=np.float32).reshape(3, 1, 2, 4)
  states = GAState(population=population, fitness=fitness, key=run_keys(0, 3, 1, stream=1))
  history = Stats(best=np.array([[[-1.0], [-2.0], [-0.5]]]), mean=np.zeros((1, 3, 1)),
                  diverged=np.zeros((1, 3, 1), np.int32))
  res = EvolveResult(states=states, initial_fitness=fitness, history=history, compile_s=0.0, run_s=1.0, env_steps=3)
  kept, folded, island, _ = islands.keep_best(s, population.max(-2), res, "ga")
  np.testing.assert_array_equal(island, [[1], [0]])
  np.testing.assert_array_equal(np.asarray(folded.states.population), population[[2, 1]])
  np.testing.assert_array_equal(folded.history.best, [[[-0.5], [-2.0]]])
  np.testing.assert_array_equal(kept, population.max(-2)[[2, 1]])
