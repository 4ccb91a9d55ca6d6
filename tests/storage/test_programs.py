"""The program store (mjx_recover.programs): a stored program is loaded instead of
traced, computes what the traced one computes bit for bit, and is keyed on the model."""

import jax
import numpy as np
import pytest

from mjx_recover.sim import damage as dmg
from mjx_recover.evolution import evaluators
from mjx_recover.storage import programs
from mjx_recover.sim.robot import load_robot


def simulate(robot, cfg):
  ev = evaluators.Evaluator(robot, cfg, "distance_x")
  sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
  # (1, 12): the shape of the session evaluator's rollout program (one scenario, a
  # generation of 3 runs x 4 offspring), which tests/evolution/test_evolve.py compiles
  # directly: this test's direct compilation may come from the persistent cache
  x = np.random.default_rng(3).uniform(-1, 1, (1, 12, 32)).astype(np.float32)
  return ev.simulate(sc, x)


def no_tracing(*args, **kwargs):
  raise RuntimeError("traced, not loaded from the store")


@pytest.mark.slow
def test_stored_program_is_loaded_not_traced_and_computes_the_same(tmp_path, monkeypatch, robot, tiny_cfg):
  store = tmp_path / "store"
  monkeypatch.setattr(programs, "folder", lambda: store)
  first = simulate(robot, tiny_cfg)  # traced, stored
  [entry] = store.glob("*.jaxprogram")

  with monkeypatch.context() as m:
    m.setattr(jax.export, "export", no_tracing)
    loaded = simulate(robot, tiny_cfg)  # a new evaluator: loaded from the entry
    other = load_robot()
    other.mj_model.opt.iterations = 3  # another model is another program
    with pytest.raises(RuntimeError, match="traced, not loaded"):
      simulate(other, tiny_cfg)
  for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(loaded)):
    np.testing.assert_array_equal(a, b)

  monkeypatch.setattr(programs, "folder", lambda: None)  # the store off: traced as before
  direct = simulate(robot, tiny_cfg)
  for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(direct)):
    np.testing.assert_array_equal(a, b)

  monkeypatch.setattr(programs, "folder", lambda: store)
  entry.write_bytes(b"not a program")  # an unreadable entry is traced again and replaced
  again = simulate(robot, tiny_cfg)
  assert entry.read_bytes() != b"not a program"
  for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again)):
    np.testing.assert_array_equal(a, b)
