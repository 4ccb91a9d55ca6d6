"""Every setting of a run, as one frozen tree: the CLI, notebooks and tests share it.

:class:`Config` holds the evolution's settings (the paper's Table 1 by default: its
values come from :mod:`mjx_recover.paper`) and, nested, the paper's detector
(``detection``), the plant trials of fault diagnosis (``faults``: fault time, episodes,
sensor noise, the diagnosis' own settings) and the behaviour repertoire
(``repertoire``). :class:`mjx_recover.config.spec.RunSpec` is what one command asked for: an experiment, its
config and the run-level choices; it is saved whole to a results folder's run.json.
Every default is stated once, here or in the part's own dataclass.
"""

from __future__ import annotations

import dataclasses
import typing

from mjx_recover import paper
from mjx_recover.sim import controller as ctl
from mjx_recover.sim import rollout as ro
from mjx_recover.sim.backends import BACKENDS
from mjx_recover.sim.robot import DEFAULT_XML
from mjx_recover.config.parts import (DetectionConfig, DiagnosisConfig, FaultTrials, GAConfig, GAParams,  # noqa: F401
                                      RepertoireConfig, SensorNoise)

RECOVERY_INITS = ("random", "intact", "repertoire")
# The search of a damaged body (recovery, upper bound): the paper's GA, or CMA-ES with the
# GA's evaluations per run (mjx_recover.evolution.search), or MAP-Elites on the damaged
# body with the repertoire's settings (for distance, not the paper's recovery fitness).
RECOVERY_METHODS = ("ga", "cmaes", "map-elites")

# --quick's repertoire: 128 genomes x (1 + 10) iterations instead of 1,024 x 101.
QUICK_REPERTOIRE = RepertoireConfig(batch=128, iterations=10)
# --quick's detection on the plant: 20 + 20 intact episodes instead of 100 + 100.
QUICK_FAULTS = FaultTrials(intact_episodes=20)

# The closed loops' evolution: 2 starts, resampled every generation, a seized joint jittered
# by up to 0.25 deg (the diagnosis estimates its angle to about 0.1 deg); Config.closed_loop.
CLOSED_LOOP_STARTS = 2
CLOSED_LOOP_LOCK_NOISE_DEG = 0.25
CLOSED_LOOP_MODEL_SPREAD = 0.1


# The parts: the GA's static sizes and traced rates, and the repertoire's settings.


@dataclasses.dataclass(frozen=True)
class Config:
  """Every setting of an experiment: one source for the CLI, notebooks and tests.

  Defaults are the paper's (Table 1) with this package's robot and episode. The flat
  fields are the evolution's (what a checkpoint is checked against); the nested parts
  are the detectors' and the repertoire's.
  """

  xml: str = str(DEFAULT_XML)
  seed: int = 0
  population: int = paper.POPULATION
  generations: int = paper.GENERATIONS
  runs: int = 1  # independent intact-gait runs; the best one is kept
  recovery_runs: int = paper.RUNS  # independent recovery runs per damage scenario
  episode_seconds: float = 10.0
  control_substeps: int = 2
  crossover_rate: float = paper.CROSSOVER_RATE
  mutation_rate: float = paper.MUTATION_RATE
  mutation_sigma: float = 1.0
  clip: bool = True
  hidden: int = 0
  bias: bool = False
  oscillator_hz: float = 0.0
  touch_encoding: str = "binary"
  chunk: int = 10  # generations per chunk (progress and checkpoint granularity)
  # "random" (the paper), "intact" (seeded with the intact genome) or "repertoire" (seeded with
  # the repertoire's best elites for each damage: mjx_recover.repertoire)
  recovery_init: str = "random"
  recovery_method: str = "ga"  # one of RECOVERY_METHODS
  # CMA-ES: each run first makes cmaes_restarts + 1 tries of cmaes_restart_generations
  # generations, then continues the best (mjx_recover.evolution.search); 0: one try.
  cmaes_restarts: int = 0
  cmaes_restart_generations: int = 50
  # Recovery's budget split: ((joint, k), ...) gives each run of the damage on that joint
  # the best (by the search's own fitness) of k independent searches, k times its
  # evaluations, all in the one program with every other damage's; () none.
  islands: tuple = ()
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
  # With several starts: each perturbed start also scores on a self-model whose friction,
  # masses, motor gains and damping are drawn off the model's at this scale, as the plant's
  # mismatch is (faults.mismatch; other draws than the plant's), so that a recovery cannot
  # owe its distance to the self-model's exact parameters. With resample_starts, drawn afresh
  # every generation. 0: every start on the model itself.
  model_spread: float = 0.0
  # The nested parts: the paper's whole-episode detector, the plant trials of fault
  # diagnosis, the behaviour repertoire.
  detection: DetectionConfig = dataclasses.field(default_factory=DetectionConfig)
  faults: FaultTrials = dataclasses.field(default_factory=FaultTrials)
  repertoire: RepertoireConfig = dataclasses.field(default_factory=RepertoireConfig)

  def __post_init__(self):
    for name in ("population", "generations", "runs", "recovery_runs", "chunk", "control_substeps",
                 "processes", "unroll", "starts", "cmaes_restarts", "cmaes_restart_generations"):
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
    if not (isinstance(self.model_spread, (int, float)) and not isinstance(self.model_spread, bool)
            and 0 <= self.model_spread < 1):
      raise ValueError(f"model_spread must be a fraction in [0, 1), got {self.model_spread!r}")
    if self.model_spread and self.starts < 2:
      raise ValueError("model_spread draws the perturbed starts' self-models: it needs starts of 2 or more")
    if not isinstance(self.resample_starts, bool):
      raise ValueError(f"resample_starts must be true or false, got {self.resample_starts!r}")
    if self.resample_starts and self.starts < 2:
      raise ValueError("resample_starts draws the perturbed starts afresh every generation: "
                       "it needs starts of 2 or more")
    if not 0 <= self.crossover_rate <= 1 or not 0 <= self.mutation_rate <= 1:
      raise ValueError("crossover_rate and mutation_rate must lie in [0, 1]")
    if self.recovery_init not in RECOVERY_INITS:
      raise ValueError(f"recovery_init must be one of {RECOVERY_INITS}, got {self.recovery_init!r}")
    if self.recovery_method not in RECOVERY_METHODS:
      raise ValueError(f"recovery_method must be one of {RECOVERY_METHODS}, got {self.recovery_method!r}")
    if self.recovery_method == "cmaes" and self.resample_starts:
      raise ValueError("recovery_method cmaes scores each sample once: resample_starts is the GA's")
    if self.recovery_method == "map-elites" and self.resample_starts:
      raise ValueError("recovery_method map-elites scores each genome once, from fixed starts: resample_starts "
                       "is the GA's")
    if self.cmaes_restarts < 0 or self.cmaes_restart_generations < 1:
      raise ValueError("cmaes_restarts must be 0 or more and cmaes_restart_generations at least 1")
    if self.cmaes_restarts and (self.cmaes_restarts + 1) * self.cmaes_restart_generations >= self.cmaes_generations:
      raise ValueError(f"{self.cmaes_restarts + 1} CMA-ES tries of {self.cmaes_restart_generations} generations "
                       f"leave none of the {self.cmaes_generations} to continue the best")
    object.__setattr__(self, "islands", _islands(self.islands))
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
  def ga(self) -> GAConfig:
    return GAConfig(population=self.population, generations=self.generations,
                       genome_size=self.controller.genome_size, clip=self.clip)

  def searches_per_run(self, joint: typing.Optional[int]) -> int:
    """How many independent searches a recovery run of the damage on ``joint`` keeps the
    best of (:attr:`islands`; 1 for any other joint, or a damage of several joints)."""
    return dict(self.islands).get(joint, 1)

  @property
  def evaluations_per_run(self) -> int:
    """Genomes one GA run scores from one start: its initial population, then its
    offspring each generation (the paper's 50 + 300 x 25 = 7,550)."""
    return self.population + self.generations * self.ga.offspring

  @property
  def cmaes_generations(self) -> int:
    """CMA-ES generations of the GA's offspring (lambda) that score at least as many:
    the paper's 302 x 25."""
    return -(-self.evaluations_per_run // self.ga.offspring)

  @property
  def ga_params(self) -> GAParams:
    return GAParams(crossover_rate=self.crossover_rate, mutation_rate=self.mutation_rate,
                       mutation_sigma=self.mutation_sigma)

  def replace(self, **changes) -> Config:
    return dataclasses.replace(self, **changes)

  def to_dict(self) -> dict:
    """The whole tree as JSON-able dicts."""
    return dataclasses.asdict(self)

  def evolution_dict(self) -> dict:
    """The flat (evolution) settings: what a checkpoint's config is compared with."""
    return {k: v for k, v in self.to_dict().items() if k not in _PARTS}

  @classmethod
  def from_dict(cls, raw: dict) -> Config:
    """The inverse of :meth:`to_dict`; a part left out keeps its defaults (a flat dict of
    a run saved before the parts existed)."""
    return _build(cls, raw, "config")

  def with_path(self, path: str, value) -> Config:
    """A copy with the setting at dotted ``path`` (``"population"``,
    ``"faults.noise.encoder_rad"``) replaced."""
    return _with_path(self, path, value)

  def at_path(self, path: str):
    """The setting at dotted ``path``."""
    node = self
    for name in path.split("."):
      node = getattr(node, name)
    return node

  @classmethod
  def closed_loop(cls, **changes) -> Config:
    """:meth:`preset` of the closed loops: see there."""
    return cls.preset(closed_loop=True, **changes)

  @classmethod
  def preset(cls, quick: bool = False, closed_loop: bool = False, **changes) -> Config:
    """The config of a preset with ``changes`` (dotted paths allowed) on top.

    ``quick``: :meth:`quick`'s small budget (a small repertoire too). ``closed_loop``: the closed loops' evolution,
    robust to a chaotic plant (from one start, a recovery evolved in the self-model owes
    much of its distance to that exact start): ``CLOSED_LOOP_STARTS`` starts, resampled
    every generation, a seized joint jittered by ``CLOSED_LOOP_LOCK_NOISE_DEG`` and the
    perturbed starts scored on self-models drawn ``CLOSED_LOOP_MODEL_SPREAD`` off (a real
    robot's model is off by about that much), unless ``changes`` say otherwise
    (``starts=1`` is the paper's one start, without any of them).
    """
    if closed_loop:
      starts = changes.get("starts", CLOSED_LOOP_STARTS)
      several = {"resample_starts": True, "lock_noise_deg": CLOSED_LOOP_LOCK_NOISE_DEG,
                 "model_spread": CLOSED_LOOP_MODEL_SPREAD} if starts > 1 else {}
      changes = {**several, "starts": starts, **changes}
    flat = {k: v for k, v in changes.items() if "." not in k}
    cfg = cls.quick(**flat) if quick else cls(**flat)
    for path, value in changes.items():
      if "." in path:
        cfg = cfg.with_path(path, value)
    return cfg

  @classmethod
  def quick(cls, **changes) -> Config:
    """A small budget that finishes in about a minute on a 2-core CPU (C MuJoCo backend).

    With ``backend="mjx"`` on XLA:CPU keep the population at 8 or below for recovery:
    jaxlib 0.10.2 hangs on the recovery program with 8 scenarios x 2 runs x 8 offspring
    (README, known issues).
    """
    return cls(**{"population": 16, "generations": 10, "recovery_runs": 2, "episode_seconds": 4.0,
                  "chunk": 5, "repertoire": QUICK_REPERTOIRE, "faults": QUICK_FAULTS,
                  **changes})


_PARTS = {"detection": DetectionConfig, "faults": FaultTrials, "repertoire": RepertoireConfig}


def _with_path(node, path: str, value):
  head, _, rest = path.partition(".")
  return dataclasses.replace(node, **{head: value if not rest else _with_path(getattr(node, head), rest, value)})


def _islands(value) -> tuple:
  """``islands`` as sorted ``(joint, k)`` pairs of integers (from a JSON list of lists, or
  the command line's ``"J:K,J:K"``), every joint once, k at least 2."""
  try:
    if isinstance(value, str):
      value = [tuple(int(v) for v in part.split(":")) for part in value.split(",")]
    pairs = tuple(sorted((j, k) for j, k in value))
  except (TypeError, ValueError):
    raise ValueError(f"islands must be J:K pairs of a joint number and a number of searches, got {value!r}") from None
  for j, k in pairs:
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (j, k)) or j < 1 or k < 2:
      raise ValueError(f"islands must pair a joint number (1 or more) with 2 or more searches, got {j!r}:{k!r}")
  if len({j for j, _ in pairs}) < len(pairs):
    raise ValueError(f"islands names a joint twice: {pairs}")
  return pairs


def _build(cls, raw: dict, where: str):
  """``cls`` from a dict of its fields, nested dataclasses from nested dicts."""
  if not isinstance(raw, dict):
    raise ValueError(f"{where} must be a mapping, got {raw!r}")
  unknown = set(raw) - {f.name for f in dataclasses.fields(cls)}
  if unknown:
    raise ValueError(f"unknown {where} keys: {sorted(unknown)}")
  kwargs = {}
  for name, value in raw.items():
    kind = _nested(cls, name)
    kwargs[name] = _build(kind, value, f"{where}.{name}") if kind is not None else value
  return cls(**kwargs)


def _nested(cls, name: str):
  """The dataclass type of field ``name`` of ``cls`` when it is one, else None."""
  default = next(f for f in dataclasses.fields(cls) if f.name == name).default_factory
  return default if default is not dataclasses.MISSING and dataclasses.is_dataclass(default) else None

