"""What MAP-Elites' final choice gives up, and what it buys, in a results folder.

    python benchmarks/final_choice.py DIR [DIR...] [--grid S] [--json OUT]

DIR is a ``recover``/``table2`` or ``upper-bound`` folder made with ``--recovery map-elites
--final-elites K --final-starts N``: its ``recovery.npz`` (``upper_bound.npz``) holds each
archive's K best elites (``final_genomes``) and their distance from the body's own start
and N - 1 perturbed ones (``final_distance_x``; with ``--upright`` the distance as the search scored it, until the
torso first turns over, less 100 m if it does: the ranking below, while the ratios shown
add the 100 m back and count the episodes that turned over). Per damage, as ratios over the
folder's intact gait (mean over runs), three ways to choose among the K:

* ``archive best``: the elite the search ranked first (its fitness, from the own start);
* ``farthest from the own start``: the candidate that goes farthest in the final
  simulation from the own start, what a table read from the exact start rewards;
* ``the choice``: the candidate farthest on average over the N starts (what the run kept).

Each is shown from the own start and on average over the N starts, and with ``--upright``
how many of its runs x N episodes turned over; ``rank correlation`` is Spearman's between
the K candidates' own-start distance and their mean (mean over runs).

``--grid S`` then replays every candidate in C MuJoCo (float64) from the own start and from
S starts no search saw (``fresh_poses``, as ``benchmarks/robustness.py``), and gives, for
every smaller choice k <= K, n <= N that the run could have made (the best of its k first
candidates by the mean over its n first final starts: exactly what ``--final-elites k
--final-starts n`` keeps from the same archive, the final starts being drawn in sequence),
the replayed distance from the own start (Table 2's number when the folder was made on C
MuJoCo) and from the unseen starts, and how many episodes end upside down; mean and lowest
over the damages.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mjx_recover.evolution import evaluators  # noqa: E402
from mjx_recover.evolution.starts import fresh_poses  # noqa: E402
from mjx_recover.sim import damage as dmg  # noqa: E402
from mjx_recover.sim.episode import TURNED_OVER_M  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402
from robustness import controller_file, replay, replay_config  # noqa: E402  (benchmarks/, this script's folder)


def _ranks(x: np.ndarray) -> np.ndarray:
  return np.argsort(np.argsort(x, -1, kind="stable"), -1, kind="stable").astype(float)


def record(folder: pathlib.Path) -> tuple[dict, dict]:
  """A folder's summary and its final choice's record: ``final_genomes`` (S, R, K, G),
  ``final_distance_x`` (S, R, K, N) and the ``damages`` (S,) names."""
  with np.load(controller_file(folder)) as z:
    if "final_distance_x" not in z.files:
      raise SystemExit(f"error: {folder} has no final choice (made without --final-elites/--final-starts, "
                       "or before its .npz kept it)")
    rec = {"final_genomes": z["final_genomes"], "final_distance_x": z["final_distance_x"],
           "damages": [str(d) for d in z["damages"]]}
  return json.loads((folder / "summary.json").read_text()), rec


def choices(summary: dict, rec: dict) -> dict:
  """{damage: {way: {own_start, mean_over_starts (ratios), turned_over, episodes}, rank_correlation,
  candidates, starts}} of one folder (:func:`record`), from its record alone (nothing simulated)."""
  per_start, damages = rec["final_distance_x"], rec["damages"]  # (S, R, K, N)
  intact, upright = summary["intact"]["distance_x"], summary["config"].get("upright", False)
  own, mean = per_start[..., 0], per_start.mean(-1)  # (S, R, K): as the run ranked them
  turned = per_start < -TURNED_OVER_M / 2 if upright else np.zeros(per_start.shape, bool)
  travelled = np.where(turned, per_start + TURNED_OVER_M, per_start)  # until it first turned over
  filled = np.isfinite(mean)
  picks = {"archive best": np.zeros(own.shape[:2], int),
           "farthest from the own start": np.argmax(np.where(filled, own, -np.inf), -1),
           "the choice": np.argmax(mean, -1)}
  out = {}
  for i, d in enumerate(damages):
    row = {}
    for way, k in picks.items():
      chosen = np.take_along_axis(travelled[i], k[i][:, None, None], 1)[:, 0]  # (R, N)
      flipped = np.take_along_axis(turned[i], k[i][:, None, None], 1)[:, 0]
      row[way] = {"own_start": float(chosen[:, 0].mean() / intact), "mean_over_starts": float(chosen.mean() / intact),
                  "turned_over": int(flipped.sum()) if upright else None,
                  "episodes": int(chosen.size)}
    rho = [np.corrcoef(_ranks(own[i, r][filled[i, r]]), _ranks(mean[i, r][filled[i, r]]))[0, 1]
           for r in range(own.shape[1]) if filled[i, r].sum() > 2]
    row["rank_correlation"] = float(np.mean(rho)) if rho else None
    row["candidates"], row["starts"] = int(own.shape[-1]), int(per_start.shape[-1])
    out[d] = row
  return out


def grid(summary: dict, rec: dict, starts: int) -> dict:
  """Every (k, n) choice of one folder (:func:`record`) replayed from the own start and ``starts`` unseen
  ones: {"k,n": {"own_start", "unseen_starts" (ratios, mean over damages and runs),
  "lowest_own_start", "lowest_unseen_starts" (the lowest damage's), "upside_down_own" (of
  "runs"), "upside_down_unseen" (of "episodes_unseen")}}."""
  cfg = replay_config(summary)
  robot, intact = load_robot(cfg.xml), summary["intact"]["distance_x"]
  candidates, per_start, names = rec["final_genomes"], rec["final_distance_x"], rec["damages"]
  s, r, k_max, n_max = per_start.shape
  poses = fresh_poses(robot, starts, seed=cfg.seed)
  own, unseen, over, own_over = (np.zeros((s, r, k_max)) for _ in range(4))
  with evaluators.PoolEvaluator(robot, cfg, "distance_x") as ev:
    for i, name in enumerate(names):
      d, flipped = replay(ev, robot, dmg.parse(name, robot), candidates[i], poses)  # (1 + starts, R, K)
      own[i], unseen[i], over[i], own_over[i] = d[0], d[1:].mean(0), flipped[1:].sum(0), flipped[0]
  out = {}
  for k in [v for v in (1, 2, 4, 8, 16, 32, 64) if v < k_max] + [k_max]:
    for n in [v for v in (1, 2, 4, 8, 16) if v < n_max] + [n_max]:
      pick = np.argmax(per_start[:, :, :k, :n].mean(-1), -1)[..., None]  # (S, R, 1)
      at = lambda a: np.take_along_axis(a, pick, -1)[..., 0]  # noqa: E731  (S, R)
      by_damage_own, by_damage_unseen = at(own).mean(1) / intact, at(unseen).mean(1) / intact
      out[f"{k},{n}"] = {"own_start": float(by_damage_own.mean()), "unseen_starts": float(by_damage_unseen.mean()),
                         "lowest_own_start": float(by_damage_own.min()),
                         "lowest_unseen_starts": float(by_damage_unseen.min()),
                         "upside_down_own": int(at(own_over).sum()), "runs": s * r,
                         "upside_down_unseen": int(at(over).sum()), "episodes_unseen": s * r * starts}
  return out


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("folders", nargs="+", type=pathlib.Path)
  ap.add_argument("--json", default=None)
  ap.add_argument("--grid", type=int, default=0, metavar="S",
                  help="replay every smaller choice from the own start and S unseen starts (C MuJoCo)")
  args = ap.parse_args(argv)
  result, records = {}, {}
  for folder in args.folders:
    if not controller_file(folder).exists():
      print(f"error: {folder}: no recovery.npz or upper_bound.npz (not a recover, table2 or upper-bound folder)",
            file=sys.stderr)
      return 2
    records[folder] = record(folder)
    result[str(folder)] = {"choices": choices(*records[folder])}
  print("| folder | damage | archive best: own / mean | farthest from the own start: own / mean | "
        "the choice: own / mean | rank correlation |")
  print("| --- | --- | --- | --- | --- | --- |")
  for folder, part in result.items():
    for d, row in part["choices"].items():
      cells = [f"{100 * row[w]['own_start']:.1f} / {100 * row[w]['mean_over_starts']:.1f} %"
               + ("" if row[w]["turned_over"] is None else f" ({row[w]['turned_over']} of {row[w]['episodes']} over)")
               for w in ("archive best", "farthest from the own start", "the choice")]
      rho = "-" if row["rank_correlation"] is None else f"{row['rank_correlation']:.2f}"
      print(f"| {pathlib.Path(folder).name} | {d} | " + " | ".join(cells) + f" | {rho} |")
  if args.grid:
    print("\n| folder | final elites, starts | own start: mean, lowest damage | unseen starts: mean, lowest "
          "damage | upside down: own start / unseen |")
    print("| --- | --- | --- | --- | --- |")
    for folder in args.folders:
      cells = result[str(folder)]["grid"] = grid(*records[folder], args.grid)
      for kn, c in cells.items():
        print(f"| {folder.name} | {kn.replace(',', ' x ')} | {100 * c['own_start']:.1f}, {100 * c['lowest_own_start']:.1f} % "
              f"| {100 * c['unseen_starts']:.1f}, {100 * c['lowest_unseen_starts']:.1f} % "
              f"| {c['upside_down_own']} of {c['runs']} / {c['upside_down_unseen']} of {c['episodes_unseen']} |")
  if args.json:
    with open(args.json, "w") as f:
      json.dump(result, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
