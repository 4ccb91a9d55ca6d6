"""The intact gait: evolved for distance along +X, its baseline trajectory kept (the
paper's "intention", which recovery and detection compare against)."""

from __future__ import annotations

import pathlib
from typing import NamedTuple, Optional

import jax
import numpy as np

from mjx_recover.config import Config
from mjx_recover.evolution.evaluators import make_evaluator
from mjx_recover.evolution.evolve import EvolveResult, evolve, generation_batch
from mjx_recover.evolution.ga import best_of, run_keys
from mjx_recover.evolution.starts import generation_starts, start_scenarios
from mjx_recover.experiments.context import RunContext
from mjx_recover.sim import damage as dmg
from mjx_recover.sim import rollout as ro
from mjx_recover.sim.robot import Robot, RobotError, load_robot
from mjx_recover.storage import plots
from mjx_recover.storage import results as rs

LABEL = "intact gait"


class IntactResult(NamedTuple):
  genome: np.ndarray  # (G,) best controller
  distance_x: float
  initial_best_distance_x: float
  trajectory: ro.Trajectory  # of the best genome, touch recorded, host arrays
  baseline_xy: np.ndarray  # (samples, 2) relative to the start: the "intention"
  run_distances: np.ndarray  # (R,) best fitness of every run (with several starts, its mean over them)
  evolve: EvolveResult
  compile_s: float  # all compilation of this experiment, the final re-simulation's included

  @property
  def intact(self) -> "Intact":
    """What recovery and detection need of this gait."""
    return Intact(self.genome, self.baseline_xy, self.distance_x, self.trajectory.touch)


def evolve_intact(robot: Robot, cfg: Config, progress=None, checkpoints=None, should_stop=None,
                  evaluator=None) -> IntactResult:
  """Evolves the intact gait (fitness: distance along +X) over ``cfg.runs`` runs.

  ``checkpoints`` and ``should_stop`` are passed to :func:`evolve`; ``evaluator``
  defaults to :func:`make_evaluator`'s (closed here if made here).
  """
  ev = evaluator or make_evaluator(robot, cfg, "distance_x", generation_batch(cfg, 1, cfg.runs))
  try:
    sc = start_scenarios(robot, cfg, [dmg.INTACT])
    res = evolve(ev, sc, run_keys(cfg.seed, 1, cfg.runs, stream=0), progress=progress,
                 checkpoints=checkpoints, should_stop=should_stop,
                 restarts=generation_starts(robot, cfg, [dmg.INTACT]))
    genomes, fitness = best_of(res.states)
    r = int(np.argmax(fitness[0]))
    genome = genomes[0, r]
    # The baseline is the gait from the model's own start (the first), as in the paper.
    traj = jax.tree.map(lambda a: a[0], ev.simulate(jax.tree.map(lambda a: a[:1], sc), genome[None]))
  finally:
    if evaluator is None:
      ev.close()
  return IntactResult(
      genome=genome,
      # With several starts the GA's fitness is their mean; the gait's distance is its own start's.
      distance_x=float(fitness[0, r]) if cfg.starts == 1 else float(traj.displacement[0]),
      initial_best_distance_x=float(np.max(res.initial_fitness[0, r])),
      trajectory=traj,
      baseline_xy=traj.relative_xy,
      run_distances=fitness[0],
      evolve=res,
      compile_s=ev.compile_s,
  )


class Intact(NamedTuple):
  """What recovery needs of the intact gait: its controller and its baseline."""

  genome: np.ndarray  # (G,)
  baseline_xy: np.ndarray  # (samples, 2), relative to the start
  distance_x: float
  touch: Optional[np.ndarray] = None  # (control_steps, feet) of the intact gait, for gait diagrams


def run(ctx: RunContext, robot: Robot, cfg: Config) -> tuple[Intact, dict]:
  """Evolves the intact gait and writes its files; returns it and its summary part."""
  with ctx.progress(LABEL, cfg.generations) as bar:
    res = evolve_intact(robot, cfg, progress=bar, checkpoints=ctx.checkpoints("intact", cfg, robot), should_stop=ctx.stop)
  if res.evolve.resumed_from:
    ctx.say(f"{LABEL}: resumed from the checkpoint of generation {res.evolve.resumed_from}")
  ev = res.evolve
  ctx.write_npz(rs.INTACT, genome=res.genome, baseline_xy=res.baseline_xy, xy=res.trajectory.xy,
                start_xy=res.trajectory.start_xy, touch=res.trajectory.touch,
                best_fitness=ev.history.best[:, 0], mean_fitness=ev.history.mean[:, 0])
  ctx.figure(plots.baseline_trajectory, "baseline_trajectory.png", res.baseline_xy, res.distance_x)
  ctx.figure(plots.fitness_curves, "intact_fitness.png",
             {f"run {r}": ev.history.best[:, 0, r] for r in range(cfg.runs)},
             "distance along +X (m)", "Intact gait: best per generation")
  ctx.say(f"{LABEL}: {res.distance_x:.3f} m along +X (initial best {res.initial_best_distance_x:.3f} m)")
  part = {
      "intact": {
          "distance_x": res.distance_x,
          "initial_best_distance_x": res.initial_best_distance_x,
          "run_distances_x": res.run_distances.tolist(),
          "final_xy": res.baseline_xy[-1].tolist(),
          "min_height": float(res.trajectory.min_height),
          "robot": robot.fingerprint(),
          "file": rs.INTACT,
      },
      "resumed_from": ev.resumed_from,
      "timing": {"compile_s": res.compile_s, "run_s": ev.run_s, "env_steps": ev.env_steps,
                 "env_steps_per_s": ev.env_steps / ev.run_s},
      "diverged_rollouts": int(ev.history.diverged.sum()),
  }
  return res.intact, part


# Settings an intact gait must share with the recovery that compares against it.
INTACT_SETTINGS = ("episode_seconds", "control_substeps", "hidden", "bias", "oscillator_hz",
                   "touch_encoding")


def load(folder: str, cfg: Config, robot: Robot) -> tuple[Intact, dict]:
  """Loads the intact gait of an earlier results folder, checking it fits ``cfg`` and was
  evolved for this robot: the same files and physics wherever they lie (a folder saved
  before robots had a fingerprint: the fingerprint of the MJCF at its stored path)."""
  path = pathlib.Path(folder)
  try:
    summary = rs.read_json(path / rs.SUMMARY)
    saved = np.load(path / summary["intact"]["file"])
    intact = Intact(saved["genome"], saved["baseline_xy"], float(summary["intact"]["distance_x"]),
                       saved["touch"])
  except (OSError, KeyError, ValueError) as e:
    raise rs.ResultsError(f"--intact {path}: no readable intact gait there ({e})") from None
  ours = same_robot(summary, cfg, robot, f"--intact {path}", "evolve a new intact gait")
  if intact.genome.shape != (cfg.controller.genome_size,):
    raise rs.ResultsError(f"--intact {path}: genome of {intact.genome.size} weights, expected "
                          f"{cfg.controller.genome_size}")
  return intact, {"intact": {**summary["intact"], "loaded_from": str(path), "robot": ours}}


def same_robot(summary: dict, cfg: Config, robot: Robot, what: str, instead: str) -> dict:
  """``robot``'s fingerprint, once the folder of ``summary`` is shown to have evolved its
  controllers for it, with the controller settings of ``cfg``; else one
  :class:`ResultsError` naming ``what`` (the flag and folder) and what to do ``instead``
  (one too for a summary without the settings and gait it reads)."""
  try:
    config, gait = dict(summary["config"]), dict(summary["intact"])
    theirs = gait.get("robot") or _stored_fingerprint(config["xml"])
  except (KeyError, TypeError, ValueError):
    raise rs.ResultsError(f"{what}: its {rs.SUMMARY} holds no settings and intact gait of a run") from None
  for key in INTACT_SETTINGS:
    if config.get(key) != getattr(cfg, key):
      raise rs.ResultsError(f"{what} was evolved with {key}={config.get(key)!r}, but this run "
                            f"uses {getattr(cfg, key)!r}; pass the same setting or {instead}")
  ours = robot.fingerprint()
  differ = [k for k in ours if theirs is None or theirs.get(k) != ours[k]]
  if differ:
    why = "its MJCF is not readable any more" if theirs is None else f"{', '.join(differ)} differ"
    raise rs.ResultsError(f"{what} was evolved for another robot than {cfg.xml} ({why}); {instead} for this one")
  return ours


def _stored_fingerprint(xml: str) -> Optional[dict]:
  """The fingerprint of the robot at an old folder's stored MJCF path (None if it is gone)."""
  try:
    return load_robot(xml).fingerprint()
  except (RobotError, OSError):
    return None
