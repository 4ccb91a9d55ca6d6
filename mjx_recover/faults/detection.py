"""Fault detection: is the current trajectory too far from the intact baseline?

The robot keeps its intact baseline trajectory (the paper's "intention"). Detection
runs the current controller on the current body and scores the trajectory with the
paper's 100-point distance (:func:`mjx_recover.fitness.trajectory_error`). A fault is
declared when the score exceeds a threshold calibrated from the intact body's own
variation: the intact controller on the intact body from slightly perturbed initial
states (every hinge angle offset by up to ``joint_noise_deg``, the torso yawed by up to
``yaw_noise_deg``), threshold = ``margin`` x the ``quantile`` of the calibration scores
(the reflex gait is chaotic: a few perturbed starts wander far, and a threshold above
the worst of them would hide real faults).
The false-alarm rate is measured on a second, independent set of perturbed starts.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mjx_recover.config.parts import DetectionConfig
from mjx_recover.sim import damage as dmg
from mjx_recover.sim.poses import perturbed_pose
from mjx_recover.sim.robot import Robot


def intact_perturbations(robot: Robot, cfg: DetectionConfig) -> list[dmg.Scenario]:
  """Calibration scenarios, then hold-out scenarios: the intact body, perturbed starts."""
  rng = np.random.default_rng(cfg.seed)
  return [dmg.scenario(robot, dmg.INTACT, qpos=perturbed_pose(robot, rng, cfg.joint_noise_deg, cfg.yaw_noise_deg))
          for _ in range(cfg.calibration + cfg.holdout)]


@dataclasses.dataclass(frozen=True)
class Calibration:
  threshold: float
  calibration_scores: np.ndarray
  holdout_scores: np.ndarray

  @property
  def false_alarm_rate(self) -> float:
    return float(np.mean(self.holdout_scores > self.threshold))


def calibrate(scores: np.ndarray, cfg: DetectionConfig) -> Calibration:
  """Threshold from the perturbed intact scores (calibration first, then hold-out)."""
  cal, hold = scores[:cfg.calibration], scores[cfg.calibration:]
  return Calibration(threshold=float(cfg.margin * np.quantile(cal, cfg.quantile)), calibration_scores=cal,
                     holdout_scores=hold)


def verdict(score: float, calibration: Calibration, damage: str) -> dict:
  return {"damage": damage, "score": float(score), "threshold": calibration.threshold,
          "detected": bool(score > calibration.threshold)}
