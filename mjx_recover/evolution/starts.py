"""The start poses every genome is scored from, and the damages it is scored on there.

One start (``Config.starts == 1``) is the paper's. With more, each genome's fitness is the
mean over the model's own start and ``starts - 1`` perturbed ones, laid out damage-major
(S x starts scenarios), optionally drawn afresh every generation (``resample_starts``),
with a seized joint's angle jittered (``lock_noise_deg``) and on self-models whose
parameters are drawn off the model's (``model_spread``).
"""

from __future__ import annotations

import jax
import numpy as np

from mjx_recover.config import Config
from mjx_recover.faults import mismatch as mm
from mjx_recover.sim import damage as dmg
from mjx_recover.sim.poses import perturbed_poses
from mjx_recover.sim.robot import Robot


def start_poses(robot: Robot, cfg: Config, generation: int = 0) -> np.ndarray:
  """(cfg.starts, nq) the poses every genome is scored from: the model's own, then
  ``starts - 1`` with every hinge and the torso yaw offset by up to ``start_noise_deg``
  (drawn from the seed; one set for every scenario and run, and for every generation
  unless ``resample_starts``, which draws generation g's from the seed and g)."""
  return np.concatenate([robot.mj_model.qpos0[None], perturbed_poses(robot, cfg.starts - 1, cfg.start_noise_deg,
                                                                     _stream(cfg, 0x57A7, generation))])


def _stream(cfg: Config, tag: int, generation: int) -> list[int]:
  """The random stream of what the starts draw (``tag``): the seed's, and with
  ``resample_starts`` each generation after the first its own (generation 0 keeps the seed's)."""
  return [cfg.seed, tag] + ([generation] if generation else [])


def start_damages(robot: Robot, cfg: Config, damages: list, generation: int = 0) -> list:
  """The (S x starts) damages the GA scores on, damage-major: each damage at every start;
  with ``lock_noise_deg``, start k >= 1 seizes each locked joint at its angle plus offset k
  (uniform within that many degrees, inside the joint's range; from the seed, and with
  ``resample_starts`` from the generation too), so that a recovery cannot owe its distance
  to the exact lock angle the diagnosis estimated."""
  offsets = np.random.default_rng(_stream(cfg, 0x10CC, generation)).uniform(
      -cfg.lock_noise_deg, cfg.lock_noise_deg, cfg.starts - 1)

  def seized(fault: dmg.Fault, offset: float) -> dmg.Fault:
    if fault.kind != "locked" or not offset:
      return fault
    return dmg.Fault("locked", fault.joint,
                     float(np.degrees(dmg.seizable(robot, fault.joint, np.radians(fault.value + offset)))))

  return [d if k == 0 else dmg.Damage(tuple(seized(f, offsets[k - 1]) for f in d.faults))
          for d in damages for k in range(cfg.starts)]


def model_errors(robot: Robot, cfg: Config, generation: int = 0) -> list:
  """(starts,) each start's self-model parameter error: None for the model's own start;
  with ``model_spread``, start k >= 1 one drawn at that scale as the plant's mismatch is
  (:func:`mjx_recover.faults.mismatch.draw`, its own numbers: not the plant's) from the
  seed, and with ``resample_starts`` from the generation too; None for every start without."""
  if not cfg.model_spread:
    return [None] * cfg.starts
  tag = (generation,) if generation else ()
  return [None] + [mm.draw(robot, cfg.model_spread, cfg.seed, index=(k, *tag)) for k in range(1, cfg.starts)]


def _fields(cfg: Config) -> tuple:
  """The model fields every start's scenario carries."""
  return dmg.FIELDS + (dmg.ERROR_FIELDS if cfg.model_spread else ())


def start_scenarios(robot: Robot, cfg: Config, damages: list) -> dmg.Scenario:
  """The (S x starts) scenarios of :func:`start_damages`, each from its pose of
  :func:`start_poses` on its self-model of :func:`model_errors` (the first is the
  damage's own start on the model itself, as in the paper)."""
  poses, errors = start_poses(robot, cfg), model_errors(robot, cfg)
  return dmg.stack([dmg.scenario(robot, d, qpos=poses[i % cfg.starts], model_error=errors[i % cfg.starts],
                                 fields=_fields(cfg))
                    for i, d in enumerate(start_damages(robot, cfg, damages))])


def generation_starts(robot: Robot, cfg: Config, damages: list):
  """With ``resample_starts``, :func:`evolve`'s ``restarts``: generation g's starts
  (:class:`mjx_recover.sim.damage.Restart`, S x starts each), laid out as
  :func:`start_scenarios` (each damage's own first, as it is); None without."""
  if not cfg.resample_starts:
    return None

  def at(generation: int) -> dmg.Restart:
    poses = start_poses(robot, cfg, generation)
    each = start_damages(robot, cfg, damages, generation)
    fields = None
    if cfg.model_spread:  # the generation's self-models: every field anew
      errors = model_errors(robot, cfg, generation)
      built = [dmg.model_fields(robot, d, errors[i % cfg.starts], _fields(cfg)) for i, d in enumerate(each)]
      fields = {k: np.stack([f[k] for f in built]) for k in built[0]}
    return dmg.Restart(qpos=np.stack([dmg.start_pose(robot, d, poses[i % cfg.starts]) for i, d in enumerate(each)]),
                       jnt_range=np.stack([dmg.joint_ranges(robot, d) for d in each]), fields=fields)

  return at


def final_scenarios(robot: Robot, cfg: Config, damages: list) -> dmg.Scenario | None:
  """The (S x final_starts) scenarios, damage-major, that a damaged body's MAP-Elites
  simulates its best elites from afresh before it keeps one
  (``cfg.repertoire.final_elites``): each damage's own start, then ``final_starts - 1``
  with every hinge and the torso yaw within ``start_noise_deg`` (their own stream of the
  seed: not the search's starts, nor the fresh ones a robustness check draws). None when
  the search keeps the archive's best as scored."""
  rc = cfg.repertoire
  if rc.final_elites == 1 and rc.final_starts == 1:
    return None
  poses = np.concatenate([robot.mj_model.qpos0[None],
                          perturbed_poses(robot, rc.final_starts - 1, cfg.start_noise_deg, [cfg.seed, 0xF1AA])])
  return dmg.stack([dmg.scenario(robot, d, qpos=pose, fields=_fields(cfg)) for d in damages for pose in poses])


def by_start(tree, starts: int):
  """Arrays (S x starts, ...) of :func:`start_scenarios` as (S, starts, ...)."""
  return jax.tree.map(lambda a: a.reshape((-1, starts) + a.shape[1:]), tree)


def fresh_poses(robot: Robot, count: int, seed: int) -> np.ndarray:
  """(count, nq) randomised starts the GA never saw (every hinge and the torso yaw
  within 1 degree, as the plant's episodes of :func:`diagnose` start)."""
  return perturbed_poses(robot, count, 1.0, [seed, 0xF5E5])
