"""What MAP-Elites' final choice gives up, and what it buys, in a results folder.

    python benchmarks/final_choice.py DIR [DIR...] [--json OUT]

DIR is a ``recover``/``table2`` folder made with ``--recovery map-elites --final-elites K
--final-starts N``: its ``recovery.npz`` holds each archive's K best elites
(``final_genomes``) and their distance from the body's own start and N - 1 perturbed ones
(``final_distance_x``; with ``--upright`` the distance as the search scored it, until the
torso first turns over, less 100 m if it does). Per damage, as ratios over the folder's intact gait (mean over
runs), three ways to choose among the K:

* ``archive best``: the elite the search ranked first (its fitness, from the own start);
* ``farthest from the own start``: the candidate that goes farthest in the final
  simulation from the own start, what a table read from the exact start rewards;
* ``the choice``: the candidate farthest on average over the N starts (what the run kept).

Each is shown from the own start and on average over the N starts, and with ``--upright``
how many of its runs x N episodes turned over; ``rank correlation`` is Spearman's between
the K candidates' own-start distance and their mean (mean over runs).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mjx_recover.sim.episode import TURNED_OVER_M  # noqa: E402


def _ranks(x: np.ndarray) -> np.ndarray:
  return np.argsort(np.argsort(x, -1, kind="stable"), -1, kind="stable").astype(float)


def choices(folder: pathlib.Path) -> dict:
  """{damage: {way: (own-start ratio, mean ratio)}, ...} of one folder, and its rank correlations."""
  with np.load(folder / "recovery.npz") as z:
    if "final_distance_x" not in z.files:
      raise SystemExit(f"error: {folder} has no final choice (made without --final-elites/--final-starts, "
                       "or before recovery.npz kept it)")
    per_start, damages = z["final_distance_x"], [str(d) for d in z["damages"]]  # (S, R, K, N)
  summary = json.loads((folder / "summary.json").read_text())
  intact, upright = summary["intact"]["distance_x"], summary["config"].get("upright", False)
  own, mean = per_start[..., 0], per_start.mean(-1)  # (S, R, K)
  filled = np.isfinite(mean)
  picks = {"archive best": np.zeros(own.shape[:2], int),
           "farthest from the own start": np.argmax(np.where(filled, own, -np.inf), -1),
           "the choice": np.argmax(mean, -1)}
  out = {}
  for i, d in enumerate(damages):
    row = {}
    for way, k in picks.items():
      at = lambda a: np.take_along_axis(a[i], k[i][:, None], -1)[:, 0] / intact  # noqa: E731
      chosen = np.take_along_axis(per_start[i], k[i][:, None, None], 1)[:, 0]  # (R, N)
      row[way] = {"own_start": float(at(own).mean()), "mean_over_starts": float(at(mean).mean()),
                  "turned_over": int((chosen < -TURNED_OVER_M / 2).sum()) if upright else None,
                  "episodes": int(chosen.size)}
    rho = [np.corrcoef(_ranks(own[i, r][filled[i, r]]), _ranks(mean[i, r][filled[i, r]]))[0, 1]
           for r in range(own.shape[1]) if filled[i, r].sum() > 2]
    row["rank_correlation"] = float(np.mean(rho)) if rho else None
    row["candidates"], row["starts"] = int(own.shape[-1]), int(per_start.shape[-1])
    out[d] = row
  return out


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("folders", nargs="+", type=pathlib.Path)
  ap.add_argument("--json", default=None)
  args = ap.parse_args(argv)
  result = {}
  for folder in args.folders:
    if not (folder / "recovery.npz").exists():
      print(f"error: {folder}: no recovery.npz (not a recover or table2 folder)", file=sys.stderr)
      return 2
    result[str(folder)] = choices(folder)
  print("| folder | damage | archive best: own / mean | farthest from the own start: own / mean | "
        "the choice: own / mean | rank correlation |")
  print("| --- | --- | --- | --- | --- | --- |")
  for folder, rows in result.items():
    for d, row in rows.items():
      cells = [f"{100 * row[w]['own_start']:.1f} / {100 * row[w]['mean_over_starts']:.1f} %"
               + ("" if row[w]["turned_over"] is None else f" ({row[w]['turned_over']} of {row[w]['episodes']} over)")
               for w in ("archive best", "farthest from the own start", "the choice")]
      rho = "-" if row["rank_correlation"] is None else f"{row['rank_correlation']:.2f}"
      print(f"| {pathlib.Path(folder).name} | {d} | " + " | ".join(cells) + f" | {rho} |")
  if args.json:
    with open(args.json, "w") as f:
      json.dump(result, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
