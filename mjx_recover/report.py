"""Table 2 as text: Markdown for people, CSV for tools, both beside the paper's numbers."""

from __future__ import annotations

import csv
import io

from mjx_recover.experiment import PAPER_INTACT_DISTANCE

CSV_FIELDS = ("joint", "name", "segment", "damage", "unadapted_distance_x", "mean_distance_x",
              "std_distance_x", "recovery_ratio", "mean_trajectory_error", "paper_mean_distance",
              "paper_std_distance", "paper_recovery_ratio")


def _num(x, fmt="{:.3f}"):
  return "-" if x is None else fmt.format(x)


def table2_markdown(rows: list[dict], intact_distance: float, runs: int) -> str:
  lines = [
      f"Intact gait: {intact_distance:.3f} m along +X (paper: {PAPER_INTACT_DISTANCE} units). "
      f"Recovery: {runs} runs per joint; distance = the recovered controller on the damaged body.",
      "",
      "| joint | name | segment | unadapted (m) | recovered (m) | recovery ratio "
      "| paper distance | paper ratio |",
      "| --- | --- | --- | --- | --- | --- | --- | --- |",
  ]
  for r in rows:
    paper = "-" if r["paper_mean_distance"] is None else \
        f"{r['paper_mean_distance']:.3f} ± {r['paper_std_distance']:.3f}"
    lines.append(
        f"| {_num(r['joint'], '{}')} | {r['name']} | {r['segment'] or '-'} "
        f"| {r['unadapted_distance_x']:.3f} | {r['mean_distance_x']:.3f} ± {r['std_distance_x']:.3f} "
        f"| {100 * r['recovery_ratio']:.1f} % | {paper} "
        f"| {_num(r['paper_recovery_ratio'] and 100 * r['paper_recovery_ratio'], '{:.1f} %')} |")
  return "\n".join(lines) + "\n"


def table2_csv(rows: list[dict]) -> str:
  buf = io.StringIO()
  w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
  w.writeheader()
  for r in rows:
    w.writerow(r)
  return buf.getvalue()


def detection_text(detection: dict) -> str:
  lines = [f"fault detection: threshold {detection['threshold']:.2f} m (summed 100-point distance); "
           f"false alarms on the intact body {100 * detection['false_alarm_rate']:.0f} %"]
  for v in detection["scenarios"]:
    lines.append(f"  {v['damage']:>12}: score {v['score']:8.2f}  {'FAULT' if v['detected'] else 'ok'}")
  return "\n".join(lines)
