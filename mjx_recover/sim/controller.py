"""The neural controller: foot touch sensors in, one target per joint motor out.

The paper's network (Fig. 2) is one layer of 4 x 8 = 32 weights and no bias:
``o_j = tanh(sum_i w_ij * s_i)``, where ``s_i`` is 1.0 while foot i touches the floor
and 0.0 otherwise (binary, "positive when the leg touches down"). Output j in [-1, 1] is
scaled linearly onto actuator j's control range, which is joint j's range (the MJCF's
position actuators inherit it), and becomes that motor's target angle.

Variants change only the genome length, which the GA reads from
:attr:`ControllerConfig.genome_size`: a bias input, a sine/cosine oscillator input,
a tanh hidden layer, or signed touch (+1 down, -1 up).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Sequence

import numpy as np

if TYPE_CHECKING:
  import jax

TOUCH_ENCODINGS = ("binary", "signed")


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
  """Architecture of the network; the default is the paper's 32-weight one.

  Attributes:
    num_inputs: touch sensors (4).
    num_outputs: motors (8).
    hidden: units in a tanh hidden layer; 0 for the paper's single layer.
    bias: add a constant-1 input (and a constant input to the hidden layer).
    oscillator_hz: if > 0, add sin and cos of 2*pi*f*t as two more inputs.
    touch_encoding: "binary" (1 down, 0 up, the paper) or "signed" (+1 down, -1 up).
    touch_threshold: contact normal force (N) above which a foot counts as down.
  """

  num_inputs: int = 4
  num_outputs: int = 8
  hidden: int = 0
  bias: bool = False
  oscillator_hz: float = 0.0
  touch_encoding: str = "binary"
  touch_threshold: float = 1e-3

  def __post_init__(self):
    if self.touch_encoding not in TOUCH_ENCODINGS:
      raise ValueError(f"touch_encoding must be one of {TOUCH_ENCODINGS}, got {self.touch_encoding!r}")
    if self.hidden < 0:
      raise ValueError(f"hidden must be >= 0, got {self.hidden}")

  @property
  def network_inputs(self) -> int:
    return self.num_inputs + int(self.bias) + (2 if self.oscillator_hz > 0 else 0)

  @property
  def layer_shapes(self) -> tuple[tuple[int, int], ...]:
    if self.hidden == 0:
      return ((self.network_inputs, self.num_outputs),)
    return ((self.network_inputs, self.hidden), (self.hidden + int(self.bias), self.num_outputs))

  @property
  def genome_size(self) -> int:
    return sum(a * b for a, b in self.layer_shapes)


def _xp(xp):
  """The array module: ``xp``, or JAX's NumPy when None (imported only then, so that the C
  MuJoCo backend's pool workers never import JAX)."""
  if xp is None:
    import jax.numpy as jnp
    return jnp
  return xp


def encode_touch(touch_force: jax.Array, cfg: ControllerConfig, xp=None) -> jax.Array:
  """Touch sensor readings (F,) in newtons -> network inputs (F,); ``xp`` jnp (None) or np."""
  xp = _xp(xp)
  down = touch_force > cfg.touch_threshold
  if cfg.touch_encoding == "binary":
    return down.astype(touch_force.dtype)
  return xp.where(down, 1.0, -1.0).astype(touch_force.dtype)


def decode(genome: jax.Array, cfg: ControllerConfig) -> tuple[jax.Array, ...]:
  """Splits a flat genome (G,) into weight matrices, each (inputs, outputs), row-major."""
  mats, start = [], 0
  for rows, cols in cfg.layer_shapes:
    mats.append(genome[start:start + rows * cols].reshape(rows, cols))
    start += rows * cols
  return tuple(mats)


def network(genome: jax.Array, inputs: jax.Array, t: jax.Array, cfg: ControllerConfig, xp=None
            ) -> jax.Array:
  """Network outputs in [-1, 1].

  Args:
    genome: (G,) weights.
    inputs: (num_inputs,) encoded touch.
    t: scalar simulated time (used only by the oscillator).
    cfg: the architecture.
    xp: ``jnp`` (MJX; None) or ``np`` (the C MuJoCo backend): one definition for both.

  Returns:
    (num_outputs,) outputs.
  """
  xp = _xp(xp)
  x = inputs
  if cfg.oscillator_hz > 0:
    phase = 2 * xp.pi * cfg.oscillator_hz * t
    x = xp.concatenate([x, xp.stack([xp.sin(phase), xp.cos(phase)]).astype(x.dtype)])
  if cfg.bias:
    x = xp.concatenate([x, xp.ones((1,), x.dtype)])
  mats = decode(genome, cfg)
  # Elementwise sums instead of matmul: exact float32 on every backend, no TF32.
  h = xp.tanh(xp.sum(x[:, None] * mats[0], axis=0))
  if len(mats) == 2:
    if cfg.bias:
      h = xp.concatenate([h, xp.ones((1,), h.dtype)])
    h = xp.tanh(xp.sum(h[:, None] * mats[1], axis=0))
  return h


def targets(outputs: jax.Array, ctrl_range: jax.Array) -> jax.Array:
  """Scales outputs (J,) in [-1, 1] onto control ranges (J, 2): -1 -> low, +1 -> high."""
  low, high = ctrl_range[:, 0], ctrl_range[:, 1]
  return low + 0.5 * (outputs + 1.0) * (high - low)


def move_legs(genome: np.ndarray, feet: Sequence[int], joints: Sequence[int], cfg: ControllerConfig
              ) -> np.ndarray:
  """The single-layer controller relabelled: foot i's touch input becomes foot
  ``feet[i]``'s and joint j's motor joint ``joints[j]``'s (a bias or oscillator input keeps
  its row); with :meth:`Robot.turn`'s labels, the same controller on the turned body.
  (..., G) -> (..., G)."""
  if cfg.hidden or len(feet) != cfg.num_inputs or len(joints) != cfg.num_outputs:
    raise ValueError(f"move_legs needs one touch input a foot, one motor a joint and no hidden layer, got {cfg}")
  genome = np.asarray(genome)
  w = genome.reshape(genome.shape[:-1] + (cfg.network_inputs, cfg.num_outputs))
  rows = np.array([*feet, *range(len(feet), cfg.network_inputs)])
  out = np.empty_like(w)
  out[..., rows[:, None], np.array(joints)[None, :]] = w
  return out.reshape(genome.shape)
