"""Which simulator runs the rollouts: MJX (JAX or Warp implementation) or C MuJoCo."""

from __future__ import annotations

import jax

BACKENDS = ("auto", "mjx", "mjx-warp", "mujoco")


def warp_available() -> bool:
  """Whether ``warp`` imports (MJX's Warp implementation needs it); initialises it.

  Warp's runtime starts here, before JAX's GPU client where this is called first (tried
  against "Warp error: unknown stream", whose cause turned out to be Warp's stream table:
  rollout.keep_jax_streams_registered).
  """
  try:
    import warp
  except ImportError:
    return False
  warp.config.quiet = True
  warp.init()
  return True


def resolve_backend(name: str) -> str:
  """"mjx", "mjx-warp" or "mujoco" for ``name``.

  "auto" is MJX-Warp on one NVIDIA GPU where ``warp`` imports (the paper's whole
  experiment in 539 s on an H200, 3.4x the 16-process C MuJoCo pool; MJX-JAX about 1,750 s
  on an H100; benchmarks/RESULTS.md), MJX-JAX on other accelerators, several GPUs or
  several processes (the Warp path runs on one device), and C MuJoCo on a CPU: on a 2-core
  CPU the C MuJoCo pool runs about 16x more env-steps per second than MJX-JAX.
  """
  if name not in BACKENDS:
    raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")
  if name == "mjx-warp" and not warp_available():
    raise ValueError("--backend mjx-warp needs NVIDIA Warp: pip install -e '.[cuda]' on a GPU "
                     "(or pip install warp-lang for its CPU backend)")
  if name != "auto":
    return name
  if jax.default_backend() == "cpu" and jax.process_count() == 1:
    return "mujoco"
  one_gpu = jax.default_backend() == "gpu" and jax.device_count() == 1
  return "mjx-warp" if one_gpu and warp_available() else "mjx"
