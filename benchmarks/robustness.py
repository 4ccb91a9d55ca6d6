"""Do recovered (or bound) controllers keep their distance off the exact start they were
selected on, and on the genuinely amputated body?

    python benchmarks/robustness.py DIR [DIR...] [--starts 8] [--json OUT]

Each DIR is a results folder of ``recover``/``table2`` (``recovery.npz``) or
``upper-bound`` (``upper_bound.npz``) with lost-segment damages. For every damage and run,
its controller is simulated in C MuJoCo (float64):

* ``exact``: on the self-model (lost segments as massless ghosts) from the damage's own
  start: the number the folder reports;
* ``starts``: the same from ``--starts`` randomised starts no search saw (every hinge and
  the torso yaw within 1 deg; :func:`mjx_recover.evolution.starts.fresh_poses`), the mean;
* ``upside_down_exact`` and ``upside_down_starts``: how many of those episodes on the
  self-model end with the torso upside down (of the runs, and of runs x starts);
* ``plant`` and ``plant_starts``: on the plant of fault diagnosis, the body amputated with
  MjSpec (the fault from t = 0, no sensor noise), from the own start and from those starts.

A controller that owes its distance to one exact initial state of a chaotic gait keeps
``exact`` and loses the rest. Prints one row per damage (ratios over the folder's intact
gait, mean over runs) and writes every number with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mjx_recover.config import Config  # noqa: E402
from mjx_recover.config.parts import SensorNoise  # noqa: E402
from mjx_recover.evolution import evaluators  # noqa: E402
from mjx_recover.evolution.starts import fresh_poses  # noqa: E402
from mjx_recover.faults import plant  # noqa: E402
from mjx_recover.sim import damage as dmg  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402

QUIET = SensorNoise(0.0, 0.0, 0.0, 0.0, 0.0)


def controller_file(folder: pathlib.Path) -> pathlib.Path:
  """The folder's file of controllers: a recovery's ``recovery.npz``, else an upper bound's."""
  return folder / ("recovery.npz" if (folder / "recovery.npz").exists() else "upper_bound.npz")


def folder_genomes(folder: pathlib.Path) -> tuple[dict, list[str], np.ndarray]:
  """The folder's summary, damage names (S,) and controllers (S, R, G)."""
  summary = json.loads((folder / "summary.json").read_text())
  with np.load(controller_file(folder)) as a:
    return summary, [str(d) for d in a["damages"]], np.asarray(a["genomes"])


def plant_distance(robot, cfg: Config, genome: np.ndarray, fault: dmg.Fault, qpos=None) -> float:
  log = plant.run(robot, genome, cfg.controller, cfg.episode, fault, 0.0, QUIET, np.random.default_rng(0),
                  start_qpos=qpos)
  x = log.true_qpos[:, robot.root_qpos[0]]
  return float(x[-1] - x[0])


def replay_config(summary: dict) -> Config:
  """A folder's settings, on C MuJoCo from one start at a time."""
  return Config.from_dict(summary["config"]).replace(backend="mujoco", starts=1, resample_starts=False)


def replay(ev, robot, damage: dmg.Damage, genomes: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """``genomes`` (..., G) on the self-model of ``damage``, from its own start and then from
  each of ``poses`` (P, nq), all in one call of ``ev``: the distance along +X and whether
  the episode ends upside down, each (1 + P, ...)."""
  sc = dmg.stack([dmg.scenario(robot, damage)] + [dmg.scenario(robot, damage, qpos=q) for q in poses])
  flat = genomes.reshape(-1, genomes.shape[-1])
  traj = ev.simulate(sc, np.broadcast_to(flat, (len(poses) + 1,) + flat.shape))
  shape = (len(poses) + 1,) + genomes.shape[:-1]
  return np.asarray(traj.displacement[..., 0]).reshape(shape), np.asarray(traj.upside_down).reshape(shape)


def measure(folder: pathlib.Path, starts: int) -> dict:
  summary, names, genomes = folder_genomes(folder)
  cfg = replay_config(summary)
  robot = load_robot(cfg.xml)  # the folder's robot
  intact = summary["intact"]["distance_x"]
  poses = fresh_poses(robot, starts, seed=cfg.seed)
  rows = []
  with evaluators.PoolEvaluator(robot, cfg, "distance_x") as ev:
    for i, name in enumerate(names):
      damage = dmg.parse(name, robot)
      (fault,) = damage.faults
      runs = genomes[i]  # (R, G)
      d, flipped = replay(ev, robot, damage, runs, poses)  # (starts + 1, R)
      amputated = np.array([[plant_distance(robot, cfg, g, fault, q) for q in [None, *poses]] for g in runs])
      rows.append({"damage": name, "exact": d[0].tolist(), "starts": d[1:].mean(0).tolist(),
                   "plant": amputated[:, 0].tolist(), "plant_starts": amputated[:, 1:].mean(1).tolist(),
                   "upside_down_exact": int(flipped[0].sum()), "upside_down_starts": int(flipped[1:].sum()),
                   "runs": len(runs)})
  search = summary.get("recovery") or summary.get("upper_bound_timing") or {}
  return {"folder": str(folder), "method": search.get("method", "ga"), "init": search.get("init", "random"),
          "upright": cfg.upright, "intact_distance_x": intact,
          "starts": starts, "rows": rows}


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("folders", nargs="+")
  ap.add_argument("--starts", type=int, default=8)
  ap.add_argument("--json", default=None)
  args = ap.parse_args(argv)
  results = [measure(pathlib.Path(f), args.starts) for f in args.folders]
  print("| folder | method | damage | exact start | from fresh starts | amputated plant | plant, fresh starts "
        "| upside down: exact / fresh starts |")
  print("| --- | --- | --- | --- | --- | --- | --- | --- |")
  for res in results:
    for r in res["rows"]:
      cells = [f"{100 * np.mean(r[k]) / res['intact_distance_x']:.1f} %" for k in ("exact", "starts", "plant",
                                                                               "plant_starts")]
      init = "" if res.get("init", "random") == "random" else f" from {res['init']}"
      print(f"| {res['folder']} | {res['method']}{init}{' upright' if res['upright'] else ''} | {r['damage']} | "
            + " | ".join(cells) + f" | {r['upside_down_exact']} of {r['runs']} / "
            f"{r['upside_down_starts']} of {r['runs'] * res['starts']} |")
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(results, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
