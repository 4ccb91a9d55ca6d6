"""Which simulator runs the rollouts: MJX (JAX or Warp implementation) or C MuJoCo."""

from __future__ import annotations

import os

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


# The per-phase plan's stated rules (constants from benchmarks/RESULTS.md, "Speed: backends,
# levers, end to end"): a C MuJoCo process runs a fixed number of env-steps per second
# whatever the batch, and an accelerator's physics step costs a floor (its kernel
# launches) plus a share per episode of the batch.
POOL_STEPS_PER_PROCESS = 10_600.0  # env-steps/s of one C MuJoCo process (16: 170,000)
STEP_SECONDS = {"mjx-warp": (0.66e-3, 0.21e-6), "mjx": (1.8e-3, 0.59e-6)}  # (floor, per episode)


def steps_per_second(engine: str, batch: int, processes: int) -> float:
  """Modelled env-steps/s of ``engine`` ("mujoco", "mjx", "mjx-warp") stepping ``batch``
  episodes at a time; the C pool is ``processes`` processes (no more than the batch)."""
  if engine == "mujoco":
    return POOL_STEPS_PER_PROCESS * max(1, min(processes, batch))
  floor, per_episode = STEP_SECONDS[engine]
  return batch / (floor + per_episode * batch)


def phase_backend(name: str, batch: int | None, processes: int | None = None) -> str:
  """The engine of a phase that steps ``batch`` episodes at a time.

  :func:`resolve_backend` of ``name``, except that under "auto" on an accelerator, in one
  process, a phase whose batch the C MuJoCo pool (``processes``, default one per core)
  runs faster by :func:`steps_per_second` goes to the pool: on a 16-core GPU host the
  paper's intact gait (25 offspring a generation) runs on the pool and Table 2 (1,000)
  on the GPU. ``batch`` None: the accelerator engine, as :func:`resolve_backend`.
  """
  engine = resolve_backend(name)
  if name != "auto" or engine == "mujoco" or batch is None or jax.process_count() > 1:
    return engine
  return faster_engine(engine, batch, processes or os.cpu_count() or 1)


def faster_engine(accelerated: str, batch: int, processes: int) -> str:
  """``accelerated`` ("mjx" or "mjx-warp") or "mujoco", whichever :func:`steps_per_second`
  rates higher at ``batch`` with a pool of ``processes``."""
  pool = steps_per_second("mujoco", batch, processes)
  return "mujoco" if pool > steps_per_second(accelerated, batch, processes) else accelerated


def self_model_backend(name: str) -> str:
  """The engine of the fault diagnosis' self-model: C MuJoCo under "auto" and "mujoco" in
  one process (it steps its pairs one control step at a time, the accelerator's worst
  case, and compiles nothing), MJX where MJX is named or the run spans processes."""
  if name in ("auto", "mujoco") and jax.process_count() == 1:
    return "mujoco"
  return "mjx"
