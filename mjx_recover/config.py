"""The settings of an experiment, and which simulator runs its rollouts."""

from __future__ import annotations

import dataclasses

import jax

from mjx_recover import controller as ctl
from mjx_recover import ga
from mjx_recover import rollout as ro
from mjx_recover.robot import DEFAULT_XML

RECOVERY_INITS = ("random", "intact", "repertoire")
BACKENDS = ("auto", "mjx", "mjx-warp", "mujoco")


@dataclasses.dataclass(frozen=True)
class Config:
  """Every setting of an experiment: one source for the CLI, notebooks and tests.

  Defaults are the paper's (Table 1) with this package's robot and episode.
  """

  xml: str = str(DEFAULT_XML)
  seed: int = 0
  population: int = 50
  generations: int = 300
  runs: int = 1  # independent intact-gait runs; the best one is kept
  recovery_runs: int = 5  # independent recovery runs per damage scenario
  episode_seconds: float = 10.0
  control_substeps: int = 2
  crossover_rate: float = 0.9
  mutation_rate: float = 0.05
  mutation_sigma: float = 1.0
  clip: bool = True
  hidden: int = 0
  bias: bool = False
  oscillator_hz: float = 0.0
  touch_encoding: str = "binary"
  chunk: int = 10  # generations per compiled chunk (progress and checkpoint granularity)
  # "random" (the paper), "intact" (seeded with the intact genome) or "repertoire" (seeded with
  # the repertoire's best elites for each damage: mjx_recover.repertoire)
  recovery_init: str = "random"
  # recovery fitness: an upside-down sample costs at least what standing still would
  # (fitness.trajectory_error); off, as in the paper
  upright: bool = False
  # "mjx" (MJX-JAX), "mjx-warp" (MJX's Warp implementation), "mujoco" (C MuJoCo process
  # pool) or "auto" (see resolve_backend)
  backend: str = "auto"
  processes: int = 0  # C MuJoCo pool size; 0: one per core
  unroll: int = 1  # MJX: control steps per compiled loop iteration (a speed knob)
  # Start poses each genome is scored from: 1 is the paper's one start; with more, the
  # fitness is the mean over that start and ``starts - 1`` perturbed ones (every hinge and
  # the torso yaw offset by up to ``start_noise_deg``, fixed for the whole evolution), so
  # that a gait cannot owe its fitness to one exact initial state (a chaotic reflex gait
  # can: the closed loop's transfer to the plant).
  starts: int = 1
  start_noise_deg: float = 1.0
  # With several starts: the perturbed ones are drawn afresh every generation and the
  # survivors are scored again with the offspring, so no fixed set of starts can be
  # over-fitted (twice the rollouts of a generation: population instead of offspring).
  resample_starts: bool = False
  # With several starts: each perturbed start also seizes a locked joint at its angle plus an
  # offset within this many degrees (the diagnosis estimates the angle to about 0.1 deg,
  # and a recovered gait can depend on the exact angle).
  lock_noise_deg: float = 0.0

  def __post_init__(self):
    for name in ("population", "generations", "runs", "recovery_runs", "chunk", "control_substeps",
                 "processes", "unroll", "starts"):
      value = getattr(self, name)
      if not isinstance(value, int) or isinstance(value, bool):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if self.population < 2:
      raise ValueError(f"population must be at least 2 (the GA needs two parents), got {self.population}")
    if self.generations < 1:
      raise ValueError(f"generations must be at least 1, got {self.generations}")
    for name in ("runs", "recovery_runs", "chunk", "unroll", "starts"):
      if getattr(self, name) < 1:
        raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
    if not self.episode_seconds > 0:
      raise ValueError(f"episode_seconds must be positive, got {self.episode_seconds}")
    if not (isinstance(self.start_noise_deg, (int, float)) and 0 <= self.start_noise_deg < 90):
      raise ValueError(f"start_noise_deg must be a number of degrees in [0, 90), got {self.start_noise_deg!r}")
    if not (isinstance(self.lock_noise_deg, (int, float)) and 0 <= self.lock_noise_deg < 90):
      raise ValueError(f"lock_noise_deg must be a number of degrees in [0, 90), got {self.lock_noise_deg!r}")
    if self.lock_noise_deg and self.starts < 2:
      raise ValueError("lock_noise_deg offsets a locked joint's angle in the perturbed starts: it needs starts "
                       "of 2 or more")
    if not isinstance(self.resample_starts, bool):
      raise ValueError(f"resample_starts must be true or false, got {self.resample_starts!r}")
    if self.resample_starts and self.starts < 2:
      raise ValueError("resample_starts draws the perturbed starts afresh every generation: "
                       "it needs starts of 2 or more")
    if not 0 <= self.crossover_rate <= 1 or not 0 <= self.mutation_rate <= 1:
      raise ValueError("crossover_rate and mutation_rate must lie in [0, 1]")
    if self.recovery_init not in RECOVERY_INITS:
      raise ValueError(f"recovery_init must be one of {RECOVERY_INITS}, got {self.recovery_init!r}")
    if self.processes < 0:
      raise ValueError(f"processes must be 0 (one per core) or more, got {self.processes}")
    if self.backend not in BACKENDS:
      raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
    self.controller  # validates the architecture

  @property
  def controller(self) -> ctl.ControllerConfig:
    return ctl.ControllerConfig(hidden=self.hidden, bias=self.bias, oscillator_hz=self.oscillator_hz,
                                touch_encoding=self.touch_encoding)

  @property
  def episode(self) -> ro.EpisodeConfig:
    return ro.EpisodeConfig(seconds=self.episode_seconds, control_substeps=self.control_substeps)

  @property
  def ga(self) -> ga.GAConfig:
    return ga.GAConfig(population=self.population, generations=self.generations,
                       genome_size=self.controller.genome_size, clip=self.clip)

  @property
  def ga_params(self) -> ga.GAParams:
    return ga.GAParams(crossover_rate=self.crossover_rate, mutation_rate=self.mutation_rate,
                       mutation_sigma=self.mutation_sigma)

  def replace(self, **changes) -> Config:
    return dataclasses.replace(self, **changes)

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, raw: dict) -> Config:
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(raw) - known
    if unknown:
      raise ValueError(f"unknown config keys: {sorted(unknown)}")
    return cls(**raw)

  @classmethod
  def quick(cls, **changes) -> Config:
    """A small budget that finishes in about a minute on a 2-core CPU (C MuJoCo backend).

    With ``backend="mjx"`` on XLA:CPU keep the population at 8 or below for recovery:
    jaxlib 0.10.2 hangs on the recovery program with 8 scenarios x 2 runs x 8 offspring
    (README, known issues).
    """
    return cls(**{"population": 16, "generations": 10, "recovery_runs": 2, "episode_seconds": 4.0,
                  "chunk": 5, **changes})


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
