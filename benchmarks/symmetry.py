"""Does a recovered controller, relabelled by a turn or a mirror of the robot, walk the
turned path on the body missing the relabelled leg, over whole episodes?

    python benchmarks/symmetry.py DIR [DIR...] [--json OUT]

Each DIR is a results folder of ``recover``/``table2`` (``recovery.npz``) or ``upper-bound``
(``upper_bound.npz``) on the default robot, read as ``robustness.py`` reads it. Every run's
controller is simulated in C MuJoCo (float64) on its own damaged body and, relabelled by the turns of 90 and 180 deg about Z and by the left-right mirror
(:meth:`Robot.turn`, :func:`controller.move_legs`), on the body missing the relabelled leg.
Prints, per damage and image, the largest gap between the turned path and the image's (m),
the runs whose paths part by more than 1 mm, with the first second at which they do, and
the image's distance along +X beside the run's own (the mirror keeps it).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mjx_recover.evolution import evaluators  # noqa: E402
from mjx_recover.sim import controller as ctl  # noqa: E402
from mjx_recover.sim import damage as dmg  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402
from robustness import folder_genomes, replay_config  # noqa: E402  (this script's folder is on sys.path)

PART_M = 1e-3
IMAGES = ((90, False), (180, False), (0, True))  # (degrees, mirror)


def measure(folder: pathlib.Path) -> list[dict]:
  summary, names, genomes = folder_genomes(folder)  # genomes (S, R, G)
  cfg = replay_config(summary)
  robot = load_robot(cfg.xml)  # the folder's robot
  seconds_per_sample = cfg.episode_seconds / cfg.episode.samples
  rows = []
  with evaluators.PoolEvaluator(robot, cfg, "distance_x") as ev:
    def paths(damage: str, runs: np.ndarray) -> np.ndarray:
      t = ev.simulate(dmg.stack([dmg.scenario(robot, dmg.parse(damage, robot))]), runs[None])
      return np.asarray(t.xy[0], np.float64) - np.asarray(t.start_xy[0], np.float64)[:, None, :]  # (R, samples, 2)
    for name, runs in zip(names, genomes):
      (fault,) = dmg.parse(name, robot).faults
      own = paths(name, runs)
      for degrees, mirror in IMAGES:
        turn = robot.turn(degrees, mirror)
        image = f"lost:{turn.joints[fault.joint - 1] + 1}"
        moved = paths(image, ctl.move_legs(runs, turn.feet, turn.joints, cfg.controller))
        gap = np.abs(moved - own @ turn.matrix.T).max(axis=-1)  # (R, samples)
        parted = [(r, float((np.argmax(g > PART_M) + 1) * seconds_per_sample)) for r, g in enumerate(gap)
                  if (g > PART_M).any()]
        rows.append({"folder": str(folder), "damage": name, "image": image, "degrees": degrees, "mirror": mirror,
                     "max_gap_m": float(gap.max()), "runs": len(runs),
                     "parted": [{"run": r, "after_s": s} for r, s in parted],
                     "distance_x": own[:, -1, 0].tolist(), "image_distance_x": moved[:, -1, 0].tolist()})
  return rows


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("folders", nargs="+")
  ap.add_argument("--json", default=None)
  args = ap.parse_args(argv)
  rows = [r for f in args.folders for r in measure(pathlib.Path(f))]
  print("| folder | damage | image of | image | largest gap (m) | runs parted by > 1 mm (after s) "
        "| distance along +X, own / image's, mean of runs (m) |")
  print("| --- | --- | --- | --- | --- | --- | --- |")
  for r in rows:
    parted = ", ".join(f"run {p['run']} ({p['after_s']:.1f} s)" for p in r["parted"]) or "none"
    how = "the mirror" if r["mirror"] else f"{r['degrees']} deg"
    print(f"| {r['folder']} | {r['damage']} | {how} | {r['image']} | {r['max_gap_m']:.2e} | "
          f"{len(r['parted'])} of {r['runs']}: {parted} | {np.mean(r['distance_x']):.3f} / "
          f"{np.mean(r['image_distance_x']):.3f} |")
  total = sum(r["runs"] for r in rows)
  print(f"{total - sum(len(r['parted']) for r in rows)} of {total} turned episodes within {PART_M} m of the turned path")
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(rows, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
