"""Recovery methods side by side, at one budget, from runs already made.

    python benchmarks/methods_table.py --budget "the paper's evaluations" --where "2-core CPU, C backend" \
        --method "paper's GA=A/summary.json,B/summary.json" --method "CMA-ES=C.json" \
        [--bound "upper bound=D/summary.json"] [--json OUT] [--markdown OUT]

Each ``--method NAME=FILE,...`` names a method and the runs that measured it: results
folders' ``summary.json`` (``table2`` rows; a ``recover`` run has one) or
``benchmarks/recovery_methods.py`` JSON files (``rows``), on the same intact gait. Its files
may split the joints (a CPU study of one joint a file: their wall times add up) or repeat
them (the same search in another device lease: a joint's runs are pooled, and the wall is
the files' mean). Each method's mean over the joints comes with a 95 % bootstrap interval
over its runs. The first method is the reproduction; ``beyond`` is the best of the others by mean ratio over
the joints every method covers, of those with no run ended upside down when there is one
(a gait on its back is not a recovery). ``--bound`` files (``upper-bound`` summaries, or
``recovery_methods.py --fitness distance_x`` JSON) give each body's bound: the farthest
run of that search, or of the seeds it started from (re-simulated with its runs). A search
seeded by a repertoire first ran every elite once on each body (the ranking): its
rollouts, shared by the runs, are named beside the evaluations. The
table's last column is the farthest any search (bound or method)
took that body, and each joint where a method's best run beats the bound is listed under
``bound_beaten``: that bound is not one.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from mjx_recover.config import Config
from mjx_recover.evolution.search import search_evaluations


def _runs(path: str) -> tuple[float, dict]:
  """(intact distance, {damage: row}) of one file, each row with run distances and counts."""
  with open(path) as f:
    raw = json.load(f)
  if "table2" in raw or "upper_bound" in raw:  # a results folder's summary.json
    intact = raw["intact"]["distance_x"]
    rows = raw.get("table2") or raw["upper_bound"]
    evaluations = search_evaluations(Config.from_dict(raw["config"]))
    wall = raw.get("timing", {}).get("wall_s")
    part = raw.get("recovery") or raw.get("upper_bound_timing") or {}
    ranking = part.get("seed_rollouts_per_damage") or None  # a seeded search's ranking (0: none)
    if part.get("init") == "repertoire" and ranking is None:
      ranking = "?"  # seeded before the summary counted it
  else:  # benchmarks/recovery_methods.py
    intact, rows = raw["intact_distance_x"], raw["rows"]
    evaluations, wall, ranking = raw["evaluations_per_run"], raw["wall_s"], None
  out = {}
  for r in rows:
    name = r.get("damage") or r["name"]
    runs, bound = np.asarray(r["run_distances_x"], float), r.get("bound_distance_x")  # a bound's: its seeds too
    out[name] = {"runs": runs, "farthest": float(runs.max() if bound is None else bound),
                 "upright": r.get("upright_fraction"),
                 "upside_down": r.get("upside_down_runs"), "wall_s": wall,
                 "evaluations": evaluations * r.get("searches_per_run", 1),  # --islands: K searches a run
                 "ranking": ranking, "file": path}
  return intact, out


def _pool(a: dict, b: dict) -> dict:
  """One damage's runs from two files of a method (the same search repeated, e.g. in another
  device lease): runs pooled, the upright share weighted by runs, the wall times kept apart."""
  if a["evaluations"] != b["evaluations"]:
    raise SystemExit(f"error: {a['file']} and {b['file']} searched with other evaluations per run "
                     f"({a['evaluations']:,} and {b['evaluations']:,}); pool only repeats of one search")
  na, nb = a["runs"].size, b["runs"].size
  upright = None if None in (a["upright"], b["upright"]) else (na * a["upright"] + nb * b["upright"]) / (na + nb)
  flipped = None if None in (a["upside_down"], b["upside_down"]) else a["upside_down"] + b["upside_down"]
  walls = None
  if a["wall_s"] is not None and b["wall_s"] is not None:
    walls = (a["wall_s"] if isinstance(a["wall_s"], list) else [a["wall_s"]]) + [b["wall_s"]]  # a list: a pool
  return {**a, "runs": np.concatenate([a["runs"], b["runs"]]), "farthest": max(a["farthest"], b["farthest"]),
          "upright": upright, "upside_down": flipped, "file": a["file"] + "," + b["file"], "wall_s": walls}


def _collect(specs: list[str]) -> tuple[list[str], dict, float]:
  """Methods in order, {method: {damage: row}}, and the intact distance they share."""
  names, table, intacts = [], {}, set()
  for spec in specs:
    name, _, files = spec.partition("=")
    if not files:
      raise SystemExit(f"error: --method/--bound wants NAME=FILE[,FILE...], got {spec!r}")
    names.append(name)
    table[name] = {}
    for path in files.split(","):
      intact, rows = _runs(path)
      intacts.add(round(intact, 6))
      for d, row in rows.items():
        table[name][d] = _pool(table[name][d], row) if d in table[name] else row
  if len(intacts) > 1:
    raise SystemExit(f"error: the runs were made on different intact gaits ({sorted(intacts)} m)")
  return names, table, intacts.pop()


def _interval(runs: list, resamples: int = 4000) -> list:
  """A 95 % percentile bootstrap interval of the mean ratio over the joints: each joint's
  runs resampled with replacement, within the joint (seeded: the same table, the same
  interval)."""
  rng = np.random.default_rng(0)
  draws = np.mean([rng.choice(r, (resamples, r.size)).mean(-1) for r in runs], axis=0)
  return [float(v) for v in np.percentile(draws, [2.5, 97.5])]


def _wall_text(walls) -> str:
  """A method's wall time: the sum over files that split the joints; pooled repeats of the
  whole table (a list a pool) give their mean and range."""
  pooled = [w for w in walls if isinstance(w, list)]
  if not pooled:
    return f"{sum(walls):,.0f}"
  if len(pooled) > 1 or len(walls) > 1:
    return "-"  # repeats that do not each cover every joint: no one table's wall
  w = pooled[0]
  return f"{np.mean(w):,.0f} (mean of {len(w)}: {min(w):,.0f}-{max(w):,.0f})"


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--method", action="append", required=True, help="NAME=FILE[,FILE...]; the first is the reproduction")
  ap.add_argument("--bound", action="append", default=[], help="NAME=FILE[,FILE...] of a search for distance")
  ap.add_argument("--budget", required=True, help="the budget in words, e.g. \"the paper's evaluations\"")
  ap.add_argument("--where", required=True, help="the machine and backend")
  ap.add_argument("--json", default=None)
  ap.add_argument("--markdown", default=None)
  args = ap.parse_args(argv)

  methods, table, intact = _collect(args.method)
  bounds, btable, b_intact = _collect(args.bound) if args.bound else ([], {}, intact)
  if round(b_intact, 6) != round(intact, 6):
    raise SystemExit("error: the bound was searched on another intact gait than the methods")
  damages = sorted(set.intersection(*(set(table[m]) for m in methods)), key=lambda d: (len(d), d))
  rows, beaten = [], []
  for d in damages:
    row = {"damage": d, "methods": {}}
    for m in methods:
      e = table[m][d]
      ratios = e["runs"] / intact
      row["methods"][m] = {"ratio_mean": float(ratios.mean()), "ratio_std": float(ratios.std()),
                           "run_ratios": ratios.round(4).tolist(), "upright_fraction": e["upright"],
                           "upside_down_runs": e["upside_down"], "runs": int(ratios.size),
                           "evaluations_per_run": e["evaluations"], "ranking_rollouts": e["ranking"],
                           "wall_s": e["wall_s"], "file": e["file"]}
    bound = max((btable[b][d]["farthest"] for b in bounds if d in btable[b]), default=None)
    best_method = max(float(table[m][d]["runs"].max()) for m in methods)
    row["bound_ratio"] = None if bound is None else bound / intact
    row["best_found_ratio"] = max(best_method, bound or -np.inf) / intact
    if bound is not None and best_method > bound:
      beaten.append(d)
    rows.append(row)
  means = {m: float(np.mean([r["methods"][m]["ratio_mean"] for r in rows])) for m in methods}
  intervals = {m: _interval([table[m][d]["runs"] / intact for d in damages]) for m in methods}
  flipped = {m: int(sum(r["methods"][m]["upside_down_runs"] or 0 for r in rows)) for m in methods}
  others = methods[1:] or methods
  best = max([m for m in others if not flipped[m]] or others, key=means.get)
  result = {"budget": args.budget, "where": args.where, "intact_distance_x": intact, "damages": damages,
            "rows": rows, "reproduction": {"method": methods[0], "mean_ratio": means[methods[0]]},
            "beyond": {"method": best, "mean_ratio": means[best],
                       "min_ratio": float(min(r["methods"][best]["ratio_mean"] for r in rows)),
                       "upside_down_runs": flipped[best]},
            "mean_ratio": means, "mean_ratio_ci95": intervals, "bound_beaten": beaten}
  lines = [f"Recovery methods at {args.budget} ({args.where}); intact gait {intact:.3f} m; ratio = mean "
           "recovered distance along +X over the intact gait's, +- std over runs; upright share / runs "
           "ended upside down; the mean's 95 % bootstrap interval over runs in brackets.", "",
           "| method | " + " | ".join(damages) + " | mean | evaluations per run | wall (s) |",
           "| --- |" + " --- |" * (len(damages) + 3)]
  for m in methods:
    cells = []
    for r in rows:
      e = r["methods"][m]
      up = "" if e["upright_fraction"] is None else f" ({100 * e['upright_fraction']:.0f} % / {e['upside_down_runs']} of {e['runs']})"
      cells.append(f"{100 * e['ratio_mean']:.1f} +- {100 * e['ratio_std']:.1f} %{up}")
    walls = {e["file"]: e["wall_s"] for e in (r["methods"][m] for r in rows)}  # one wall time a file (or pool)
    wall = "-" if None in walls.values() else _wall_text(walls.values())
    evaluations = sorted({r["methods"][m]["evaluations_per_run"] for r in rows})
    ranking = sorted({r["methods"][m]["ranking_rollouts"] for r in rows} - {None}, key=str)
    shared = (" + the ranking (" + ", ".join("uncounted" if k == "?" else f"{k:,}" for k in ranking)
              + " rollouts a joint, shared by its runs)") if ranking else ""
    lo, hi = intervals[m]
    lines.append(f"| {m} | " + " | ".join(cells) + f" | {100 * means[m]:.1f} % ({100 * lo:.1f}-{100 * hi:.1f}) | "
                 + ", ".join(f"{e:,}" for e in evaluations) + shared + f" | {wall} |")
  lines.append("| best run of any search | " + " | ".join(f"{100 * r['best_found_ratio']:.1f} %" for r in rows)
               + " | | | |")
  if bounds:
    lines.append("| bound (" + ", ".join(bounds) + ") | " + " | ".join(
        "-" if r["bound_ratio"] is None else f"{100 * r['bound_ratio']:.1f} %" for r in rows) + " | | | |")
  if beaten:
    lines += ["", f"Not a bound on {', '.join(beaten)}: a recovery method's run went farther."]
  text = "\n".join(lines) + "\n"
  print(text)
  if args.markdown:
    with open(args.markdown, "w") as f:
      f.write(text)
  if args.json:
    with open(args.json, "w") as f:
      json.dump(result, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
