"""What `--islands` could have kept: each run's searches replayed, three ways to choose.

    python benchmarks/island_choice.py DIR [DIR...] [--starts 8] [--json OUT]

DIR is a ``recover``/``table2`` folder made with ``--islands``: its ``recovery.npz`` holds
every search's controller (``island_genomes``) and the search's own score of it
(``island_score``). Each controller is replayed in C MuJoCo (float64) from the body's own
start, from the run's final starts (the own start and 7 perturbed ones, as
``--final-starts 8`` draws them) and from ``--starts`` starts no search saw (``fresh_poses``,
as ``benchmarks/robustness.py``). Per damage, as ratios over the folder's intact gait (mean
over runs), the controller each run would keep:

* ``the search's score``: what the run kept (for the GA, the paper's fitness);
* ``own-start distance``: the farthest from the own start, what a table read from that
  start rewards;
* ``final starts' mean``: the farthest on average over the final starts (with ``--upright``,
  an episode that ends upside down counts ``TURNED_OVER_M`` less).

Each is shown from the own start and from the unseen starts, with how many of those
episodes end upside down.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mjx_recover.evolution import evaluators  # noqa: E402
from mjx_recover.evolution.starts import fresh_poses, perturbed_poses  # noqa: E402
from mjx_recover.sim import damage as dmg  # noqa: E402
from mjx_recover.sim.episode import TURNED_OVER_M  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402
from robustness import replay, replay_config  # noqa: E402  (benchmarks/, this script's folder)

FINAL_STARTS = 8
CHOICES = ("the search's score", "own-start distance", "final starts' mean")


def measure(folder: pathlib.Path, starts: int) -> dict:
  summary = json.loads((folder / "summary.json").read_text())
  with np.load(folder / "recovery.npz") as z:
    if "island_genomes" not in z.files:
      raise SystemExit(f"error: {folder} has no islands' record (made without --islands)")
    names, genomes = [str(d) for d in z["damages"]], z["island_genomes"]
    score, owner = z["island_score"], z["island_damage"]
  cfg = replay_config(summary)
  robot = load_robot(cfg.xml)
  intact = summary["intact"]["distance_x"]
  final = perturbed_poses(robot, FINAL_STARTS - 1, cfg.start_noise_deg, [cfg.seed, 0xF1AA])
  fresh = fresh_poses(robot, starts, seed=cfg.seed)
  rows = []
  with evaluators.PoolEvaluator(robot, cfg, "distance_x") as ev:
    for i, name in enumerate(names):
      mine = np.flatnonzero(owner == i)  # this damage's searches, its own first: (K,)
      damage = dmg.parse(name, robot)
      d, up = replay(ev, robot, damage, genomes[mine], final)  # (final starts, K, R)
      f, fup = replay(ev, robot, damage, genomes[mine], fresh)  # (1 + starts, K, R)
      ranked = np.where(up, d - TURNED_OVER_M, d) if cfg.upright else d
      picks = {CHOICES[0]: np.argmax(score[mine], 0), CHOICES[1]: np.argmax(d[0], 0),
               CHOICES[2]: np.argmax(ranked.mean(0), 0)}
      runs = np.arange(genomes.shape[1])
      rows.append({"damage": name, "searches": len(mine), "own_start": f[0].T.tolist(),
                   "choices": {c: {"picked": p.tolist(), "own": float(f[0, p, runs].mean() / intact),
                                   "fresh": float(f[1:, p, runs].mean() / intact),
                                   "upside_down_fresh": int(fup[1:, p, runs].sum())} for c, p in picks.items()}})
  return {"folder": str(folder), "starts": starts, "intact_distance_x": intact, "rows": rows}


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("folders", nargs="+")
  ap.add_argument("--starts", type=int, default=8)
  ap.add_argument("--json", default=None)
  args = ap.parse_args(argv)
  results = [measure(pathlib.Path(f), args.starts) for f in args.folders]
  print("| folder | damage | searches a run | kept by | own start | unseen starts | upside down, unseen |")
  print("| --- | --- | --- | --- | --- | --- | --- |")
  for res in results:
    for r in res["rows"]:
      for c, e in r["choices"].items():
        print(f"| {res['folder']} | {r['damage']} | {r['searches']} | {c} | {100 * e['own']:.1f} % | "
              f"{100 * e['fresh']:.1f} % | {e['upside_down_fresh']} of {len(e['picked']) * res['starts']} |")
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(results, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
