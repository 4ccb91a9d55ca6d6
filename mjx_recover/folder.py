"""A results folder, loaded in one call: its settings, summary, gait, tables and arrays,
and a replay of any saved controller on any damage (``mjx_recover.load(folder)``).

The files of a folder and the keys of its arrays are listed in docs/results.md.
"""

from __future__ import annotations

import functools
import pathlib
from typing import Optional

import jax
import numpy as np

from mjx_recover.config import Config
from mjx_recover.config.spec import RunSpec
from mjx_recover.evolution.evaluators import make_evaluator
from mjx_recover.experiments.intact import Intact
from mjx_recover.sim import damage as dmg
from mjx_recover.sim import rollout as ro
from mjx_recover.sim.robot import Robot, load_robot
from mjx_recover.storage import results as rs


class Results:
  """One results folder (read-only: nothing here writes to it).

  Attributes:
    path: the folder.
    spec: what the command asked for (run.json).
    summary: summary.json as a dict.
  """

  def __init__(self, path):
    self.path = pathlib.Path(path)
    try:
      self.summary = rs.read_json(self.path / rs.SUMMARY)
    except (OSError, ValueError) as e:
      raise rs.ResultsError(f"{self.path}: not a results folder ({rs.SUMMARY}: {e})") from None
    run = self.path / rs.RUN
    self.spec = RunSpec.from_json(rs.read_json(run)) if run.exists() else RunSpec(
        experiment=self.summary.get("experiment", "pipeline"), config=Config.from_dict(self.summary["config"]))

  @property
  def config(self) -> Config:
    return self.spec.config

  @functools.cached_property
  def robot(self) -> Robot:
    """The robot the run used (its MJCF path as stored)."""
    return load_robot(self.config.xml)

  @property
  def table2(self) -> list[dict]:
    """Table 2's rows (empty for an experiment without one)."""
    return self.summary.get("table2", [])

  def arrays(self, name: str) -> dict:
    """The arrays of ``name``.npz (``"intact"``, ``"recovery"``, ``"upper_bound"``,
    ``"repertoire"``) as a dict of numpy arrays."""
    with np.load(self.path / f"{name}.npz") as z:
      return {k: z[k] for k in z.files}

  @functools.cached_property
  def intact(self) -> Intact:
    """The intact gait: its genome, baseline trajectory, distance and touch states."""
    part = self.summary["intact"]
    source = pathlib.Path(part.get("loaded_from", self.path))
    a = np.load(source / part["file"])
    return Intact(a["genome"], a["baseline_xy"], float(part["distance_x"]), a["touch"])

  def genome(self, damage: str, run: Optional[int] = None) -> np.ndarray:
    """(G,) the recovered controller of ``damage`` (a name in recovery.npz's
    ``damages``): run ``run``, or the run with the least trajectory error."""
    rec = self.arrays("recovery")
    names = [str(d) for d in rec["damages"]]
    if damage not in names:
      raise ValueError(f"{damage!r} was not recovered in {self.path}; these were: {', '.join(names)}")
    i = names.index(damage)
    return rec["genomes"][i, int(np.argmin(rec["error"][i])) if run is None else run]

  def replay(self, genome: np.ndarray, damage: str = "intact") -> ro.Trajectory:
    """The trajectory (torso path, touch states, uprightness) of ``genome`` on the body
    with ``damage`` (any damage text: ``"lost:5"``, ``"limp:3,weak:2:0.5"``), from the
    model's own start, with this run's config and this machine's backend."""
    robot = self.robot
    body = dmg.parse(damage, robot)
    with make_evaluator(robot, self.config, "distance_x") as ev:
      traj = ev.simulate(dmg.stack([dmg.scenario(robot, body)]), np.asarray(genome, np.float32)[None, None])
    return jax.tree.map(lambda a: a[0, 0], traj)


def load(path) -> Results:
  """The results folder at ``path``."""
  return Results(path)
