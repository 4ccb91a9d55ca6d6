"""Fault detection by residuals: observation minus the self-model's prediction.

A residual is observation minus prediction, per sensor component (a quaternion's as a
rotation vector), divided by that component's residual spread on intact runs (the
sensor noise carried through the re-synchronisation plus what remains of the
self-model's error), so that its square is 1 on average for the intact robot.
Detection watches two statistics of each component's square: a one-sided CUSUM,
``g = max(0, g + z^2 - 1 - drift)``, which catches a large change at once, and the 40th
percentile of the last 0.6 s, which catches a steady moderate one (a limp hip) that the
CUSUM's level, set by the intact robot's short bursts, lets through for over a second.
The touch sensors are watched by the CUSUM alone: their residual is a disagreement (0 or
+-1), whose running percentile is 0 on every intact calibration episode but jumps to its
full value when a foot's contact differs for most of a window, so it has no level to
calibrate. An alarm is raised when one of them passes ``margin`` x its own largest value
over intact calibration episodes. With the torso and touch sensors only, each foot's
silence (the seconds since its touch sensor last read contact, no self-model needed)
raises the alarm too when it passes ``silence_margin`` x that foot's longest silence on
the calibration episodes: a lost foot never touches again, while the torso may carry on
much as before.
"""


from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from mjx_recover.config.parts import DiagnosisConfig
from mjx_recover.faults.plant import Channels
from mjx_recover.sim.robot import Robot
from mjx_recover.faults.observer import SENSOR_SETS


SCALE_FLOOR = 1e-4  # residual spreads below this are taken as this (noise-free calibration)
TORSO_COMPONENTS = 9  # position, orientation (a rotation vector) and gyro, 3 each


def _quat_error(q_obs: np.ndarray, q_pred: np.ndarray) -> np.ndarray:
  """Rotation vectors (..., 3) of q_obs * conj(q_pred), small-angle (w kept positive)."""
  w1, v1 = q_obs[..., :1], q_obs[..., 1:]
  w2, v2 = q_pred[..., :1], -q_pred[..., 1:]
  w = w1 * w2 - np.sum(v1 * v2, -1, keepdims=True)
  v = w1 * v2 + w2 * v1 + np.cross(v1, v2)
  return 2 * np.sign(np.where(w == 0, 1, w)) * v


def residuals(obs: np.ndarray, pred: np.ndarray, ch: Channels) -> np.ndarray:
  """Components (..., L, J + 3 + 3 + 3 + F) of observation minus prediction.

  ``obs`` (..., L + 1, D) from the window's start, ``pred`` (..., L, D) for steps 1..L.
  """
  o = obs[..., 1:, :]
  return np.concatenate([o[..., ch.encoders] - pred[..., ch.encoders],
                         o[..., ch.position] - pred[..., ch.position],
                         _quat_error(o[..., ch.quaternion], pred[..., ch.quaternion]),
                         o[..., ch.gyro] - pred[..., ch.gyro],
                         o[..., ch.touch] - pred[..., ch.touch]], -1)


def components(robot: Robot, sensors: str) -> np.ndarray:
  """Indices of the residual components a sensor set observes."""
  if sensors not in SENSOR_SETS:
    raise ValueError(f"sensor set must be one of {SENSOR_SETS}, got {sensors!r}")
  j = robot.num_joints
  n = j + TORSO_COMPONENTS + robot.num_feet
  return np.arange(n) if sensors == "all" else np.arange(j, n)


def continuous(robot: Robot, use: np.ndarray) -> np.ndarray:
  """The components of ``use`` that are not touch sensors (the last ``num_feet``)."""
  return use[use < robot.num_joints + TORSO_COMPONENTS]


def statistic(r: np.ndarray, scale: np.ndarray, use: np.ndarray, log_scale: np.ndarray | None = None
              ) -> np.ndarray:
  """Per-step statistic (..., L): the mean squared normalised residual of ``use``
  (summed over a window, the negative log-likelihood that ranks hypotheses).

  With ``log_scale`` (the calibration's scales), a component whose ``scale`` differs
  from it adds ``log(scale^2 / log_scale^2)``: the Gaussian likelihood's normaliser, so
  that hypotheses predicting a component with different confidence stay comparable.
  """
  z = r[..., use] / scale[..., use]
  cost = z * z
  if log_scale is not None:
    cost = cost + 2 * np.log(scale[..., use] / log_scale[use])
  return np.mean(cost, -1)


def cusum(s: np.ndarray, drift: float) -> np.ndarray:
  """One-sided CUSUM (..., L) of statistics whose intact mean is 1."""
  g = np.zeros(s.shape[:-1])
  out = np.empty_like(s)
  for t in range(s.shape[-1]):
    g = np.maximum(0.0, g + s[..., t] - 1.0 - drift)
    out[..., t] = g
  return out


class Calibration(NamedTuple):
  """What intact episodes set, for one sensor set and noise level."""

  scale: np.ndarray  # (components,) residual spread
  threshold: float  # alarm level of the detectors (in units of each component's reach)
  use: np.ndarray  # the residual components of this sensor set
  reach: np.ndarray  # (components,) each one's largest CUSUM over the calibration episodes
  # the components of ``use`` the persistence statistic watches (not the binary touch sensors)
  persist_use: np.ndarray
  # (components,) each one's largest persistence statistic there (ones: none, persist_steps 0)
  persist_reach: np.ndarray
  drift: float  # the CUSUM's drift
  persist_steps: int  # the persistence statistic's window, control steps (0: off)
  persist_quantile: float
  # A locked hypothesis' own joint encoder is predicted to within the encoder's noise and
  # the lock's slack (DiagnosisConfig.lock_slack_rad), not the intact spread.
  lock_scale: float
  # (components,) the intact residuals' mean, subtracted before anything is judged
  # (zeros unless DiagnosisConfig.offsets).
  offset: np.ndarray
  # (feet,) each foot's longest silence (s) over the calibration episodes; None: silence
  # not watched (every sensor, or DiagnosisConfig.silence_margin 0)
  silence_reach: np.ndarray | None = None
  silence_margin: float = 0.0


def silence(touch: np.ndarray, control_dt: float) -> np.ndarray:
  """(..., L, F) seconds since each foot's touch sensor last read contact, at observations
  1..L of ``touch`` (..., L + 1, F) (0/1 readings; the residuals' steps); counted from the
  first observation where a foot has not touched since."""
  out = np.empty(touch.shape, np.float64)
  since = np.zeros(touch.shape[:-2] + touch.shape[-1:])
  for t in range(touch.shape[-2]):
    since = np.where(touch[..., t, :] > 0.5, 0.0, since + (t > 0) * control_dt)
    out[..., t, :] = since
  return out[..., 1:, :]


def detector(r: np.ndarray, cal: Calibration, silent: np.ndarray | None = None) -> np.ndarray:
  """(..., L) the largest of the per-component detectors, each divided by its reach (its
  largest value on intact calibration episodes): a CUSUM of the squared normalised
  residuals and, unless off, their running quantile (:func:`persistence`, on
  ``cal.persist_use``); where ``cal`` watches silence, each foot's :func:`silence`
  ``silent`` (..., L, F) too, scaled so that ``silence_margin`` x its reach meets the
  threshold.

  One pair per sensor component rather than one of their mean: a single broken joint
  moves a few components a lot, which a mean over all of them would dilute.
  """
  r = r - cal.offset
  g = np.max(component_cusums(r, cal.scale, cal.use, cal.drift) / cal.reach[cal.use][:, None], axis=-2)
  if cal.persist_steps and cal.persist_use.size:
    p = persistence(r, cal.scale, cal.persist_use, cal.persist_steps, cal.persist_quantile)
    g = np.maximum(g, np.max(p / cal.persist_reach[cal.persist_use][:, None], axis=-2))
  if cal.silence_reach is not None:
    if silent is None:
      raise ValueError("this calibration watches the feet's silence: pass silent")
    g = np.maximum(g, np.max(silent / cal.silence_reach, -1) * (cal.threshold / cal.silence_margin))
  return g


def component_cusums(r: np.ndarray, scale: np.ndarray, use: np.ndarray, drift: float) -> np.ndarray:
  """(..., C, L) one CUSUM per used component of the squared normalised residuals (..., L, C)."""
  z = r[..., use] / scale[use]
  return cusum(np.moveaxis(z * z, -1, -2), drift)


def persistence(r: np.ndarray, scale: np.ndarray, use: np.ndarray, steps: int, quantile: float) -> np.ndarray:
  """(..., C, L) per used component, the ``quantile`` of its squared normalised residual
  over the last ``steps`` control steps (0 until that many have passed)."""
  z = r[..., use] / scale[use]
  z2 = np.moveaxis(z * z, -1, -2)  # (..., C, L)
  out = np.zeros_like(z2)
  if z2.shape[-1] >= steps:
    windows = np.lib.stride_tricks.sliding_window_view(z2, steps, axis=-1)  # (..., C, L - steps + 1, steps)
    for c in range(z2.shape[-2]):  # one component at a time: the windows are steps x the residuals
      out[..., c, steps - 1:] = np.quantile(windows[..., c, :, :], quantile, axis=-1)
  return out


def calibrate(r_intact: np.ndarray, robot: Robot, sensors: str, cfg: DiagnosisConfig,
              encoder_noise_rad: float, control_dt: float, silent: np.ndarray | None = None) -> Calibration:
  """Scales and alarm levels from intact-hypothesis residuals (E, L, C) of intact
  episodes whose encoders had noise ``encoder_noise_rad`` (the sensor's specification);
  with ``cfg.offsets``, about each component's mean there. With the torso and touch
  sensors only (and ``cfg.silence_margin``), the feet's longest silences from the same
  episodes' :func:`silence` ``silent`` (E, L, F)."""
  flat = r_intact.reshape(-1, r_intact.shape[-1])
  offset = flat.mean(0) if cfg.offsets else np.zeros(flat.shape[-1])
  r_intact, flat = r_intact - offset, flat - offset
  scale = np.maximum(np.sqrt(np.mean(flat * flat, 0)), SCALE_FLOOR)
  use = components(robot, sensors)
  persist_use = continuous(robot, use)
  steps = int(round(cfg.persist_s / control_dt))
  reach, persist_reach = np.ones_like(scale), np.ones_like(scale)
  reach[use] = np.maximum(component_cusums(r_intact, scale, use, cfg.drift).max(axis=(0, 2)), SCALE_FLOOR)
  if steps:
    p = persistence(r_intact, scale, persist_use, steps, cfg.persist_quantile)
    persist_reach[persist_use] = np.maximum(p.max(axis=(0, 2)), SCALE_FLOOR)
  watch_silence = sensors == "torso" and cfg.silence_margin > 0
  if watch_silence and silent is None:
    raise ValueError("the torso-only detector watches the feet's silence: pass silent")
  silence_reach = np.maximum(silent.max(axis=(0, 1)), control_dt) if watch_silence else None
  return Calibration(scale=scale, threshold=float(cfg.margin), use=use, reach=reach, persist_use=persist_use,
                     persist_reach=persist_reach,
                     drift=cfg.drift, persist_steps=steps, persist_quantile=cfg.persist_quantile,
                     lock_scale=math.hypot(encoder_noise_rad, cfg.lock_slack_rad), offset=offset,
                     silence_reach=silence_reach, silence_margin=cfg.silence_margin)


def first_alarm(g: np.ndarray, threshold: float) -> np.ndarray:
  """(...,) index of the first step above ``threshold``, -1 for none."""
  above = g > threshold
  return np.where(above.any(-1), np.argmax(above, -1), -1)
