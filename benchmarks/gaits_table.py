"""The reproduction's Table 2 from several intact gaits, against the paper's, from runs already made.

    python benchmarks/gaits_table.py --gait "seed 0=A/summary.json" --gait "seed 1=B/summary.json,C/summary.json" \
        [--json OUT] [--markdown OUT]

Each ``--gait NAME=FILE,...`` names one intact gait and the ``table2`` summaries recovered from it
(several files when its joints were run apart). For every gait and for the mean over the gaits
the table gives each joint's recovery ratio beside the paper's, how many joints are within 10
points of the paper's, the mean ratio (and, per gait, the mean recovered distance it divides
by the gait's), and the paper's two qualitative claims: a lower-segment
loss recovers more than a whole leg, and the rear legs' losses cost more than the front legs'
(their ratios are lower). A claim is judged over the joints that gait covers.

Two means of 5 runs differ by chance too: for each joint the table also counts the gait's
mean as *consistent* with the paper's when the difference is under two standard errors of a
difference of means, sqrt(s_ours^2 / n_ours + s_paper^2 / 5), from each side's run spread (the
paper's std of distance over its intact distance; both Bessel-corrected, the paper's as printed).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

WITHIN = 0.10  # the tolerance: within 10 points of the paper's ratio
PAPER_RUNS = 5  # "We run the experiments five times for each joint"


def _rows(paths: list[str]) -> dict[int, dict]:
  """{joint: table2 row} of one gait's summaries; a joint twice is an error."""
  out: dict[int, dict] = {}
  for path in paths:
    with open(path) as f:
      raw = json.load(f)
    if "table2" not in raw:
      raise SystemExit(f"{path}: not a table2 summary (no 'table2' rows)")
    for r in raw["table2"]:
      if r["joint"] in out:
        raise SystemExit(f"{path}: joint {r['joint']} is already in another file of this gait")
      out[r["joint"]] = dict(r, intact_distance_x=raw["intact"]["distance_x"], backend=raw["backend"],
                             device=raw["device"]["kind"])
  return out


def _claims(ratio: dict[int, float], rows: dict[int, dict]) -> dict:
  """The paper's two claims over the joints in ``ratio``: group means and whether each holds."""
  def mean(keep):
    vals = [v for j, v in ratio.items() if keep(rows[j])]
    return float(np.mean(vals)) if vals else None
  lower, whole = mean(lambda r: r["segment"] == "lower"), mean(lambda r: r["segment"] == "upper")
  rear, front = mean(lambda r: "rear" in r["name"]), mean(lambda r: "front" in r["name"])
  def both(a, b):
    return None if a is None or b is None else bool(a > b)
  return {"lower_segment": lower, "whole_leg": whole, "lower_recovers_more": both(lower, whole),
          "rear": rear, "front": front, "rear_costs_more": both(front, rear)}


def table(gaits: dict[str, list[str]]) -> dict:
  """Per gait and over the gaits: ratios, the paper's, joints within 10 points, mean, claims."""
  per = {name: _rows(paths) for name, paths in gaits.items()}
  joints = sorted(set().union(*per.values()))
  first = {j: next(rows[j] for rows in per.values() if j in rows) for j in joints}
  paper = {j: first[j]["paper_recovery_ratio"] for j in joints}
  out = {"paper": paper, "names": {j: first[j]["name"] for j in joints}, "gaits": {}}

  def paper_se2(j):  # the paper's standard error of its mean ratio, squared
    r = first[j]
    return (r["paper_std_distance"] * r["paper_recovery_ratio"] / r["paper_mean_distance"]) ** 2 / PAPER_RUNS

  def summary(ratio, upside, rows, se2=None):
    near = [j for j in ratio if paper[j] is not None and abs(ratio[j] - paper[j]) <= WITHIN]
    row = {"ratio": ratio, "mean_ratio": float(np.mean(list(ratio.values()))),
           "within_10_points": near, "upside_down_runs": upside, **_claims(ratio, rows)}
    if se2 is not None:
      z = {j: float((ratio[j] - paper[j]) / np.sqrt(se2[j] + paper_se2(j))) for j in ratio if paper[j] is not None}
      row.update(z=z, consistent=[j for j, v in z.items() if abs(v) < 2])
    return row

  for name, rows in per.items():
    ratio = {j: float(r["recovery_ratio"]) for j, r in sorted(rows.items())}
    se2 = {j: float(np.var(np.asarray(r["run_distances_x"]) / r["intact_distance_x"], ddof=1)
                    / len(r["run_distances_x"])) for j, r in rows.items()}
    upside = int(sum(r.get("upside_down_runs") or 0 for r in rows.values()))
    some = next(iter(rows.values()))
    out["gaits"][name] = dict(summary(ratio, upside, rows, se2), files=gaits[name],
                              mean_distance_x=float(np.mean([r["mean_distance_x"] for r in rows.values()])),
                              intact_distance_x=some["intact_distance_x"],
                              where=sorted({f"{r['device']}, {r['backend']}" for r in rows.values()}))
  full = [j for j in joints if all(j in rows for rows in per.values())]
  if full:  # the mean over the gaits, on the joints every gait covers
    ratio = {j: float(np.mean([per[g][j]["recovery_ratio"] for g in per])) for j in full}
    upside = int(sum(per[g][j].get("upside_down_runs") or 0 for g in per for j in full))
    out["over_gaits"] = summary(ratio, upside, first)
  return out


def markdown(t: dict) -> str:
  cols = list(t["gaits"]) + (["mean over gaits"] if "over_gaits" in t else [])
  def col(c):
    return t["over_gaits"] if c == "mean over gaits" else t["gaits"][c]
  def pct(v):
    return "-" if v is None else f"{100 * v:.1f} %"
  def yes(v):
    return "-" if v is None else ("holds" if v else "does not")
  heads = [f"{c} ({t['gaits'][c]['intact_distance_x']:.3f} m; {'; '.join(t['gaits'][c]['where'])})"
           if c in t["gaits"] else c for c in cols]
  lines = ["| joint | " + " | ".join(heads) + " | the paper |", "|" + " --- |" * (len(cols) + 2)]
  for j, name in t["names"].items():
    lines.append(f"| {j} {name} | " + " | ".join(pct(col(c)["ratio"].get(j)) for c in cols)
                 + f" | {pct(t['paper'][j])} |")
  paper_mean = np.mean([v for v in t["paper"].values() if v is not None])
  rows = [("mean", lambda s: pct(s["mean_ratio"]), pct(paper_mean)),
          ("mean recovered distance", lambda s: f"{s['mean_distance_x']:.3f} m" if "mean_distance_x" in s else "-", ""),
          ("joints within 10 points", lambda s: f"{len(s['within_10_points'])} of {len(s['ratio'])}", ""),
          ("joints within 2 standard errors", lambda s: f"{len(s['consistent'])} of {len(s['z'])}"
           if "z" in s else "-", ""),
          ("lower segment / whole leg", lambda s: f"{pct(s['lower_segment'])} / {pct(s['whole_leg'])}", ""),
          ("lower segment recovers more", lambda s: yes(s["lower_recovers_more"]), "holds"),
          ("rear / front legs", lambda s: f"{pct(s['rear'])} / {pct(s['front'])}", ""),
          ("rear legs cost more", lambda s: yes(s["rear_costs_more"]), "holds"),
          ("runs ended upside down", lambda s: str(s["upside_down_runs"]), "")]
  for label, cell, theirs in rows:
    lines.append(f"| {label} | " + " | ".join(cell(col(c)) for c in cols) + f" | {theirs} |")
  return "\n".join(lines) + "\n"


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--gait", action="append", required=True, metavar="NAME=FILE,...")
  p.add_argument("--json")
  p.add_argument("--markdown")
  a = p.parse_args(argv)
  gaits = {}
  for spec in a.gait:
    name, sep, files = spec.partition("=")
    if not sep or not files:
      p.error(f"--gait {spec!r}: expected NAME=FILE[,FILE...]")
    gaits[name] = files.split(",")
  try:
    t = table(gaits)
  except OSError as e:
    print(f"gaits_table: {e.filename}: {e.strerror}", file=sys.stderr)
    return 1
  text = markdown(t)
  print(text, end="")
  if a.markdown:
    with open(a.markdown, "w") as f:
      f.write(text)
  if a.json:
    with open(a.json, "w") as f:
      json.dump(t, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
