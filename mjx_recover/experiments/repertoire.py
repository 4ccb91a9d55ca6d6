"""The behaviour repertoire against the GA: MAP-Elites over each foot's duty factor on the
intact body, then recovery of each amputation by the repertoire's best elite on it
(Intelligent Trial and Error's idea, without its Bayesian optimisation)."""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Optional

import numpy as np

from mjx_recover.config import Config
from mjx_recover.evolution import repertoire as rp
from mjx_recover.evolution.evaluators import make_evaluator
from mjx_recover.experiments.context import RunContext, Step
from mjx_recover.experiments.intact import Intact
from mjx_recover.sim import damage as dmg
from mjx_recover.sim.robot import Robot
from mjx_recover.storage import plots, report
from mjx_recover.storage import results as rs

LABEL = "repertoire"


def run(ctx: RunContext, robot: Robot, cfg: Config, intact: Intact, intact_folder: Optional[str]) -> dict:
  """Builds the repertoire, recovers the 8 amputations from it, and compares with the GA
  (the Table 2 of ``intact_folder``, when that folder holds one)."""
  rcfg = cfg.repertoire
  damages = dmg.amputations(robot)
  with make_evaluator(robot, cfg, "distance_x", rcfg.batch) as ev:
    with ctx.progress(LABEL, rcfg.iterations + 1) as bar:
      def progress(done, total, coverage, best):
        bar(Step(done, total, f"cells filled {100 * coverage:.0f} % best {best:.3f} m"))

      built = rp.build(robot, cfg, rcfg, ev, progress=progress,
                       check_stop=lambda: ctx.check_stop("the repertoire build", True),
                       checkpoints=ctx.checkpoints(LABEL, cfg, robot, repertoire=dataclasses.asdict(rcfg)))
    rec = rp.recover(robot, intact, built.archive, damages, ev)
  ga_rows, ga_wall = {}, None
  if intact_folder is not None:
    earlier = rs.read_json(pathlib.Path(intact_folder) / rs.SUMMARY)
    ga_rows = {r["damage"]: r for r in earlier.get("table2", [])}
    ga_wall = earlier.get("recovery", {}).get("run_s")
  rows = []
  for i, damage in enumerate(damages):
    ga_row = ga_rows.get(damage.name)
    rows.append({**dmg.scenario_columns(robot, damage), "distance_x": float(rec.distance_x[i]),
                 "error": float(rec.error[i]), "recovery_ratio": float(rec.distance_x[i] / intact.distance_x),
                 "upright_fraction": float(rec.trajectory.upright_fraction[i]),
                 "upside_down": bool(rec.trajectory.upside_down[i]),
                 "ga_recovery_ratio": ga_row["recovery_ratio"] if ga_row else None})
  part = {"cells": int(rcfg.bins ** robot.num_feet), "filled": int(np.isfinite(built.archive.fitness).sum()),
          "bins": rcfg.bins, "batch": rcfg.batch, "iterations": rcfg.iterations, "rollouts": built.rollouts,
          "build_wall_s": built.wall_s, "recovery_wall_s": rec.wall_s, "ga_recovery_wall_s": ga_wall,
          "best_distance_x": float(np.max(built.archive.fitness)), "rows": rows, "file": "repertoire.npz"}
  if ctx.primary:
    rp.save(ctx.out / "repertoire.npz", built, rcfg)
  ctx.figure(plots.repertoire_grid, "repertoire.png", built.archive.fitness, rcfg.bins,
             [f.site.replace("foot_", "") for f in robot.spec.feet])
  ctx.table("repertoire.md", report.repertoire_markdown(part, intact.distance_x))
  return {"repertoire": part}
