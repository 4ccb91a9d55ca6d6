"""The nested parts of the config tree: the GA's sizes and rates, the paper's detector,
the plant's sensor noise, the residual detector and bank, the plant trials, the
repertoire. Frozen dataclasses (the GA's rates a NamedTuple pytree, traced)."""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

from mjx_recover import paper


class GAParams(NamedTuple):
  """Traced hyper-parameters (Table 1)."""

  crossover_rate: float = paper.CROSSOVER_RATE
  mutation_rate: float = paper.MUTATION_RATE
  mutation_sigma: float = 1.0


@dataclasses.dataclass(frozen=True)
class GAConfig:
  """Static sizes and choices (changing them recompiles)."""

  population: int = paper.POPULATION
  generations: int = paper.GENERATIONS
  genome_size: int = 32
  init_low: float = -1.0
  init_high: float = 1.0
  clip: bool = True

  def __post_init__(self):
    if self.population < 2:
      raise ValueError(f"population must be at least 2 (two parents), got {self.population}")
    if self.generations < 1:
      raise ValueError(f"generations must be at least 1, got {self.generations}")
    if self.genome_size < 1:
      raise ValueError(f"genome_size must be at least 1, got {self.genome_size}")

  @property
  def survivors(self) -> int:
    return self.population // 2

  @property
  def offspring(self) -> int:
    return self.population - self.survivors


# How MAP-Elites makes a child (RepertoireConfig.variation).
VARIATIONS = ("mutation", "iso-line", "mixed")


@dataclasses.dataclass(frozen=True)
class RepertoireConfig:
  """MAP-Elites settings.

  Attributes:
    bins: cells per descriptor dimension (duty factor in [0, 1] cut into equal bins).
    batch: genomes simulated per iteration (the first iteration's are random).
    iterations: iterations after the random one.
    variation: how a child is made from the archive: "mutation", the GA's mutation of one
      elite; or "iso-line", Iso+LineDD (Vassiliades and Mouret 2018, QDax's
      ``isoline_variation``) of two elites x, y: ``x + iso_sigma N(0, I) + line_sigma N(0, 1) (y - x)``;
      or "mixed": the first half of each batch by the mutation, the rest by Iso+LineDD (as
      QDax's ``MixingEmitter`` splits a batch between two operators).
    iso_sigma, line_sigma: Iso+LineDD's spreads, in genome units (the genome range is 2 wide).
    final_elites, final_starts: a damaged body's MAP-Elites (recovery, upper bound) keeps,
      of each archive's ``final_elites`` best elites, the one whose performance is best on
      average from the body's own start and ``final_starts - 1`` perturbed ones, each
      elite simulated afresh (1 and 1: the archive's best, as the search scored it).
      On a chaotic gait the archive's best is partly luck (a start, or MJX-Warp's float
      rounding, that the search will not see again).
  """

  bins: int = 5
  batch: int = 1024
  iterations: int = 100
  variation: str = "mutation"
  iso_sigma: float = 0.02
  line_sigma: float = 0.2
  final_elites: int = 1
  final_starts: int = 1

  def __post_init__(self):
    for name in ("bins", "batch", "iterations", "final_elites", "final_starts"):
      value = getattr(self, name)
      if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"repertoire {name} must be a positive integer, got {value!r}")
    if self.variation not in VARIATIONS:
      raise ValueError(f"variation must be one of {VARIATIONS}, got {self.variation!r}")
    for name in ("iso_sigma", "line_sigma"):
      value = getattr(self, name)
      if not isinstance(value, (int, float)) or isinstance(value, bool) or not 0 <= value < math.inf:
        raise ValueError(f"{name} must be a finite number at least 0, got {value!r}")


@dataclasses.dataclass(frozen=True)
class DetectionConfig:
  """The paper's whole-episode detector: a threshold of ``margin`` x the ``quantile`` of the
  trajectory errors of perturbed intact starts (hinges and yaw within the noise)."""

  calibration: int = 16  # perturbed intact episodes that set the threshold
  holdout: int = 16  # independent perturbed intact episodes that measure false alarms
  joint_noise_deg: float = 1.0
  yaw_noise_deg: float = 1.0
  margin: float = 1.5
  quantile: float = 0.9
  seed: int = 12345


@dataclasses.dataclass(frozen=True)
class SensorNoise:
  """Standard deviations of the plant's sensors (and the touch flip probability)."""

  encoder_rad: float = 0.002  # about 0.1 deg: a 12-bit magnetic encoder
  position_m: float = 0.002  # motion capture
  orientation_rad: float = 0.005  # IMU attitude, per axis
  gyro_rad_s: float = 0.02
  # Probability a touch reading is wrong. Off by default: the touch-reflex gait runs on
  # these readings, and 1 % flips take the paper-settings gait from 6.37 m to 0.55 m.
  touch_flip: float = 0.0

  def __post_init__(self):
    for f in dataclasses.fields(self):
      value = getattr(self, f.name)
      if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ValueError(f"sensor noise {f.name} must be a finite number >= 0, got {value!r}")
    if self.touch_flip > 0.5:
      raise ValueError(f"touch_flip is a probability of at most 0.5, got {self.touch_flip}")


@dataclasses.dataclass(frozen=True)
class DiagnosisConfig:
  """Settings of the residual detector, the observer and the hypothesis bank
  (:mod:`mjx_recover.faults`; how each value was chosen: benchmarks/RESULTS.md, "Fault
  detection and diagnosis").

  Attributes:
    resync_every: control steps between re-synchronisations to the observed state.
    torso_resync_every: the same with the torso and touch sensors only, while detecting
      and while ranking hypotheses: a longer prediction lets a fault's effect on the torso
      grow above the noise before the next re-synchronisation, and carries less of the
      noise into the unseen velocities.
    torso_onset_s, torso_onset_step_s: how far before its alarm, and in what steps, the
      torso-only bank also starts its hypotheses (the fault's onset; 0 s: from the
      alarm only).
    detector_gain, bank_gain: how much of a re-synchronisation's position correction
      (observed - predicted, over the interval since the last one) is added to the
      velocities the sensors do not see, while detecting and while ranking hypotheses
      (0: carried over from the prediction; 1: a finite-difference estimate).
    lock_slack_rad: how far a locked joint's encoder may stray from the locked
      hypothesis' prediction beyond the encoder's noise (the joint bends in its lock).
    lock_refinements: how many times a locked hypothesis' angle is moved by its own
      encoder's mean residual over the window and the hypothesis run again.
    still_factor: an encoder whose readings over the ranking window spread less than
      this x the lock's residual spread reads a still joint (locked, or on its stop limp).
    drift: CUSUM drift ``k``: how far above its intact mean the statistic must sit to
      accumulate.
    margin: a component alarms when a statistic passes margin x its largest value over
      the calibration episodes (each component its own level).
    persist_s, persist_quantile: the second statistic of every component: the
      ``persist_quantile`` quantile of its squared normalised residual over the last
      ``persist_s`` seconds (0 s: CUSUM only); it catches a steady moderate excess (a
      limp hip) that the CUSUM's level lets through.
    window_s: seconds after the alarm over which the hypotheses are ranked.
    torso_window_s: the same for the torso and touch sensors only: without encoders a
      fault shows only through what it does to the torso, which takes longer to tell
      one joint's fault from another's.
    watch_s: seconds after the fault's time that the detector watches: its calibration
      maxima and false alarms are over the first ``fault_time + watch_s`` seconds of an
      episode, and an alarm later than that is no detection (the ranking windows run past
      it, but do not lengthen what the detector is calibrated on).
    silence_margin: with the torso and touch sensors only, the detector also watches each
      foot's silence (the seconds since its touch sensor last read contact) and alarms when
      it passes this x that foot's longest silence over the calibration episodes: a lost
      foot never touches again, which the torso may not show for seconds (0: off). The
      every-sensor set does not watch it: a lost segment's encoder reads 0 at once.
    weak_factor: the motor strength of the "weak" hypotheses.
    offsets: subtract each residual component's mean over the intact calibration
      episodes before detection and ranking (the self-model's steady error on this plant,
      an encoder's bias among it), and measure its spread about that mean.
  """

  resync_every: int = 1
  torso_resync_every: int = 5
  torso_onset_s: float = 1.0
  torso_onset_step_s: float = 0.2
  detector_gain: float = 0.0
  bank_gain: float = 1.0
  lock_slack_rad: float = 0.005
  lock_refinements: int = 1
  still_factor: float = 3.0
  drift: float = 1.0
  margin: float = 2.0
  persist_s: float = 0.6
  persist_quantile: float = 0.4
  window_s: float = 2.0
  torso_window_s: float = 4.0
  watch_s: float = 3.0
  silence_margin: float = 1.2
  weak_factor: float = 0.5
  offsets: bool = False

  def window_of(self, sensors: str) -> float:
    """Seconds the bank ranks the hypotheses of sensor set ``sensors`` over."""
    return self.torso_window_s if sensors == "torso" else self.window_s

  def __post_init__(self):
    for name in ("resync_every", "torso_resync_every"):
      if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
        raise ValueError(f"{name} must be a whole number >= 1, got {getattr(self, name)!r}")
    if not (self.torso_onset_s >= 0 and self.torso_onset_step_s > 0):
      raise ValueError("torso_onset_s must be >= 0 and torso_onset_step_s > 0")
    if not (self.silence_margin == 0 or self.silence_margin >= 1):
      raise ValueError(f"silence_margin must be 0 (off) or >= 1, got {self.silence_margin!r}")
    if not isinstance(self.lock_refinements, int) or self.lock_refinements < 0:
      raise ValueError(f"lock_refinements must be a whole number >= 0, got {self.lock_refinements!r}")
    if not (self.drift >= 0 and self.margin >= 1 and min(self.window_s, self.torso_window_s, self.watch_s) > 0
            and self.weak_factor >= 0
            and min(self.detector_gain, self.bank_gain) >= 0 and self.lock_slack_rad > 0
            and self.still_factor >= 0 and self.persist_s >= 0 and 0 <= self.persist_quantile <= 1):
      raise ValueError("drift must be >= 0, margin >= 1, window_s, torso_window_s and watch_s > 0, "
                       "weak_factor >= 0, the gains >= 0, "
                       "lock_slack_rad > 0, still_factor >= 0, persist_s >= 0 and persist_quantile in [0, 1]")


@dataclasses.dataclass(frozen=True)
class FaultTrials:
  """The plant trials of fault detection and diagnosis (``--experiment detect`` and the
  closed loops).

  Attributes:
    fault_time: seconds into a plant episode at which the fault strikes.
    intact_episodes: intact plant episodes that calibrate the detector, and as many
      again that measure its false alarms.
    noise: the plant's sensor noise.
    mismatch: the scale of the plant's parameter errors against the self-model (friction,
      masses, motor gains, damping, encoder biases: :mod:`mjx_recover.faults.mismatch`),
      drawn once from the run's seed; 0: the plant is the model plus the fault.
    diagnosis: the residual detector's and the hypothesis bank's settings.
    deploy_spread: the closed loops deploy, of a damage's recovery runs, the one whose
      distance holds best (the largest worst case) on ``deploy_models`` self-models whose
      parameters are drawn off the model's at this scale (no plant is run to choose it);
      0: the run that goes farthest in the self-model itself.
    deploy_models: how many self-models ``deploy_spread`` draws.
  """

  fault_time: float = 1.0
  intact_episodes: int = 100
  noise: SensorNoise = dataclasses.field(default_factory=SensorNoise)
  mismatch: float = 0.0
  diagnosis: DiagnosisConfig = dataclasses.field(default_factory=DiagnosisConfig)
  deploy_spread: float = 0.1
  deploy_models: int = 8

  def __post_init__(self):
    if not (isinstance(self.fault_time, (int, float)) and self.fault_time > 0):
      raise ValueError(f"fault_time must be positive, got {self.fault_time}")
    if not isinstance(self.intact_episodes, int) or self.intact_episodes < 1:
      raise ValueError(f"intact_episodes must be at least 1, got {self.intact_episodes}")
    if not (isinstance(self.mismatch, (int, float)) and 0 <= self.mismatch < 1):
      raise ValueError(f"plant mismatch must be a fraction in [0, 1), got {self.mismatch!r}")
    if not (isinstance(self.deploy_spread, (int, float)) and not isinstance(self.deploy_spread, bool)
            and 0 <= self.deploy_spread < 1):
      raise ValueError(f"deploy_spread must be a fraction in [0, 1), got {self.deploy_spread!r}")
    if not isinstance(self.deploy_models, int) or isinstance(self.deploy_models, bool) or self.deploy_models < 1:
      raise ValueError(f"deploy_models must be at least 1, got {self.deploy_models!r}")
