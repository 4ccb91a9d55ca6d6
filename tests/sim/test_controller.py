"""The controller maps touch to motor targets exactly as the paper's Fig. 2 network."""

import jax.numpy as jnp
import numpy as np
import pytest

from mjx_recover.sim import controller as ctl

PAPER = ctl.ControllerConfig()


def test_paper_network_has_32_weights():
  assert PAPER.genome_size == 32
  assert ctl.ControllerConfig(bias=True).genome_size == 5 * 8
  assert ctl.ControllerConfig(hidden=6).genome_size == 4 * 6 + 6 * 8
  assert ctl.ControllerConfig(hidden=6, bias=True).genome_size == 5 * 6 + 7 * 8
  assert ctl.ControllerConfig(oscillator_hz=1.0).genome_size == 6 * 8


def test_touch_is_binary_above_threshold():
  force = jnp.array([0.0, 5e-4, 2e-3, 9.0])
  np.testing.assert_array_equal(ctl.encode_touch(force, PAPER), [0, 0, 1, 1])
  signed = ctl.ControllerConfig(touch_encoding="signed")
  np.testing.assert_array_equal(ctl.encode_touch(force, signed), [-1, -1, 1, 1])


def test_outputs_by_hand():
  # w[i, j] = weight from sensor i to motor j, genome row-major.
  w = np.zeros((4, 8), np.float32)
  w[0, 0] = 0.5
  w[2, 0] = 0.25
  w[1, 3] = -1.0
  w[3, 7] = 0.75
  touch = jnp.array([1.0, 1.0, 1.0, 0.0])  # foot 4 in the air
  out = np.asarray(ctl.network(jnp.asarray(w.ravel()), touch, 0.0, PAPER))
  expected = np.zeros(8)
  expected[0] = np.tanh(0.5 + 0.25)
  expected[3] = np.tanh(-1.0)
  expected[7] = 0.0  # its only input is the lifted foot
  np.testing.assert_allclose(out, expected, rtol=1e-6, atol=1e-7)


def test_no_touch_gives_mid_range_targets():
  genome = jnp.linspace(-1, 1, 32)
  out = ctl.network(genome, jnp.zeros(4), 0.0, PAPER)
  np.testing.assert_array_equal(out, np.zeros(8))


def test_targets_span_each_range():
  rng = jnp.array([[-1.0, 1.0], [0.0, 2.0], [-0.5, 0.1]])
  np.testing.assert_allclose(ctl.targets(jnp.array([-1.0, 1.0, 0.0]), rng), [-1.0, 2.0, -0.2], atol=1e-7)


def test_bias_and_hidden_layer_by_hand():
  cfg = ctl.ControllerConfig(num_inputs=1, num_outputs=1, hidden=1, bias=True)
  # layer 1: inputs (touch, 1) -> 1 hidden; layer 2: (hidden, 1) -> 1 output.
  genome = jnp.array([0.3, -0.2, 0.8, 0.1])
  out = ctl.network(genome, jnp.array([1.0]), 0.0, cfg)
  h = np.tanh(0.3 - 0.2)
  np.testing.assert_allclose(out, [np.tanh(0.8 * h + 0.1)], rtol=1e-6)


def test_oscillator_input_by_hand():
  cfg = ctl.ControllerConfig(num_inputs=1, num_outputs=1, oscillator_hz=0.5)
  genome = jnp.array([0.0, 0.7, 0.4])  # touch, sin, cos
  t = 0.5  # phase pi/2: sin 1, cos 0
  out = ctl.network(genome, jnp.array([1.0]), t, cfg)
  np.testing.assert_allclose(out, [np.tanh(0.7)], rtol=1e-5, atol=1e-6)


def test_bad_architecture_is_refused():
  with pytest.raises(ValueError, match="touch_encoding"):
    ctl.ControllerConfig(touch_encoding="analog")
