"""Table 2 as text: Markdown for people, CSV for tools, both beside the paper's numbers."""

from __future__ import annotations

import csv
import io

import numpy as np

from mjx_recover import paper

CSV_FIELDS = ("joint", "name", "segment", "damage", "unadapted_distance_x", "mean_distance_x",
              "std_distance_x", "recovery_ratio", "mean_trajectory_error", "upright_fraction",
              "upside_down_runs", "paper_joint", "paper_mean_distance",
              "paper_std_distance", "paper_recovery_ratio")


def _num(x, fmt="{:.3f}"):
  return "-" if x is None else fmt.format(x)


def table2_markdown(rows: list[dict], intact_distance: float, runs: int, upright: bool = False,
                    search: str = "the paper's GA", by_distance: bool = False) -> str:
  """Table 2 with the paper's columns beside ours; ``search`` names the recovery's search
  (``by_distance``: one for distance, whose upright term counts the way until the torso
  first turns over and ranks a gait that turns over below every one that does not)."""
  term = ("" if not upright else " (fitness with the upright term: the distance until the torso first turns "
          "upside down, a gait that turns over ranked below every upright one)" if by_distance else
          " (fitness with the upright term: an upside-down sample costs at least standing still)")
  lines = [
      f"Intact gait: {intact_distance:.3f} m along +X (paper: {paper.INTACT_DISTANCE} units). "
      f"Recovery by {search}: {runs} runs per joint{term}; distance = the recovered controller on the damaged body; "
      f"upright = share of the 100 samples with the torso's up axis above the horizontal (mean of runs).",
      "",
      "| joint | name | segment | unadapted (m) | recovered (m) | recovery ratio | upright "
      "| ended upside down | paper joint | paper distance | paper ratio |",
      "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
  ]
  for r in rows:
    theirs = "-" if r["paper_mean_distance"] is None else \
        f"{r['paper_mean_distance']:.3f} ± {r['paper_std_distance']:.3f}"
    lines.append(
        f"| {_num(r['joint'], '{}')} | {r['name']} | {r['segment'] or '-'} "
        f"| {r['unadapted_distance_x']:.3f} | {r['mean_distance_x']:.3f} ± {r['std_distance_x']:.3f} "
        f"| {100 * r['recovery_ratio']:.1f} % | {100 * r['upright_fraction']:.0f} % "
        f"| {r['upside_down_runs']} of {runs} | {_num(r.get('paper_joint'), '{}')} | {theirs} "
        f"| {_num(r['paper_recovery_ratio'] and 100 * r['paper_recovery_ratio'], '{:.1f} %')} |")
  return "\n".join(lines) + "\n"


def upper_bound_markdown(rows: list[dict], intact_distance: float, runs: int, search: str) -> str:
  """The upper bound's table; ``search`` names the search and its budget."""
  lines = [
      f"Each damaged body evolved for distance along +X ({search}, {runs} runs): the most any "
      f"recovery of it could travel, the farthest of the runs and of the seeds they started from, all "
      f"simulated afresh in one program. Intact gait: "
      f"{intact_distance:.3f} m.",
      "",
      "| joint | name | segment | best of runs (m) | mean of runs (m) | best seed (m) | upper bound / intact |",
      "| --- | --- | --- | --- | --- | --- | --- |",
  ]
  for r in rows:
    seed = r.get("seed_max_distance_x")
    lines.append(f"| {_num(r['joint'], '{}')} | {r['name']} | {r['segment'] or '-'} "
                 f"| {r['max_distance_x']:.3f} | {r['mean_distance_x']:.3f} ± {r['std_distance_x']:.3f} "
                 f"| {'-' if seed is None else f'{seed:.3f}'} | {100 * r['upper_bound_ratio']:.1f} % |")
  return "\n".join(lines) + "\n"


def repertoire_markdown(part: dict, intact_distance: float) -> str:
  ga_wall = part["ga_recovery_wall_s"]
  lines = [
      f"Repertoire: {part['filled']} of {part['cells']} cells filled ({part['bins']} bins per foot's duty "
      f"factor), {part['rollouts']:,} rollouts, built in {part['build_wall_s']:.1f} s; best "
      f"{part['best_distance_x']:.3f} m. Recovery of the 8 amputations from it (every elite on every "
      f"damaged body, one batched rollout): {part['recovery_wall_s']:.1f} s"
      + (f", against the GA's {ga_wall:.1f} s." if ga_wall else " (no GA Table 2 in the --intact folder)."),
      f"Intact gait: {intact_distance:.3f} m.",
      "",
      "| joint | name | segment | repertoire (m) | repertoire ratio | upright | ended upside down | GA ratio |",
      "| --- | --- | --- | --- | --- | --- | --- | --- |",
  ]
  for r in part["rows"]:
    lines.append(f"| {r['joint']} | {r['name']} | {r['segment']} | {r['distance_x']:.3f} "
                 f"| {100 * r['recovery_ratio']:.1f} % | {100 * r['upright_fraction']:.0f} % "
                 f"| {'yes' if r['upside_down'] else 'no'} "
                 f"| {_num(r['ga_recovery_ratio'] and 100 * r['ga_recovery_ratio'], '{:.1f} %')} |")
  return "\n".join(lines) + "\n"


def table2_csv(rows: list[dict]) -> str:
  buf = io.StringIO()
  w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
  w.writeheader()
  for r in rows:
    w.writerow(r)
  return buf.getvalue()


def detection_text(detection: dict) -> str:
  """The paper's whole-episode detector's lines."""
  lines = [f"the paper's fault detection (whole episode): threshold {detection['threshold']:.2f} m (summed 100-point distance); "
           f"false alarms on the intact body {100 * detection['false_alarm_rate']:.0f} %"]
  for v in detection["scenarios"]:
    lines.append(f"  {v['damage']:>12}: score {v['score']:8.2f}  {'FAULT' if v['detected'] else 'ok'}")
  return "\n".join(lines)


def plant_detection_text(part: dict) -> str:
  """The main job's detection line: the residual detector on the plant, per sensor set."""
  lines = []
  for s in part["summary"]:
    fa = part["false_alarms"][s["sensors"]]
    worst = "" if s["max_delay_s"] is None else f" (worst {s['max_delay_s']:.2f} s)"
    lines.append(f"  {s['sensors']:>5} sensors: {s['detected']} of {s['faults']} detected, {s['within_1s']} within "
                 f"1 s{worst}; top-1 diagnosis {100 * s['top1']:.0f} %; false alarms {fa['alarms']} of "
                 f"{fa['episodes']} intact episodes")
  head = (f"fault detection on the plant (residual detector, noisy sensors, fault at "
          f"{part['settings']['fault_time_s']:g} s; diagnosis.md):")
  return "\n".join([head, *lines])


def diagnosis_summary(rows: list[dict]) -> list[dict]:
  """Per (noise, sensor set): detection rate, how many within 1 s of the fault (the
  issue's target), worst and mean delay, top-1 and top-3 accuracy."""
  out = []
  for noise in dict.fromkeys(r["noise"] for r in rows):
    for sensors in dict.fromkeys(r["sensors"] for r in rows):
      part = [r for r in rows if r["noise"] == noise and r["sensors"] == sensors]
      delays = [r["detection_delay_s"] for r in part if r["detected"]]
      out.append({"noise": noise, "sensors": sensors, "faults": len(part),
                  "detected": sum(r["detected"] for r in part),
                  "within_1s": sum(d <= 1.0 for d in delays),
                  "max_delay_s": max(delays) if delays else None,
                  "mean_delay_s": sum(delays) / len(delays) if delays else None,
                  "top1": sum(r["diagnosed_correctly"] for r in part) / len(part),
                  "top3": sum(r["in_top3"] for r in part) / len(part)})
  return out


def diagnosis_markdown(rows: list[dict], summary: list[dict], false_alarms: dict, settings: dict) -> str:
  """The detection and diagnosis tables: the totals, then one row per fault."""
  def delay(x):
    return "-" if x is None else f"{x:.2f}"

  mismatch = settings.get("mismatch")
  lines = ["Residual fault detection and diagnosis on the plant (C MuJoCo, genuinely damaged"
           + (f", parameter errors against the self-model at scale {mismatch['scale']:g}" if mismatch else "")
           + f"; fault at {settings['fault_time_s']:g} s; {len(settings['hypotheses'])} hypotheses ranked over "
           f"{settings['window_s']:g} s after the alarm (torso only: "
           f"{settings.get('torso_window_s', settings['window_s']):g} s, from the likeliest start up to "
           f"{settings.get('torso_onset_s', 0):g} s before it)"
           + (f"; alarms looked for up to {settings['watch_s']:g} s after the fault" if "watch_s" in settings else "")
           + f"; re-synchronised every {settings['resync_every']} "
           f"control steps ({settings.get('torso_resync_every', settings['resync_every'])} "
           f"with the torso only); alarm at {settings['margin']:g} x each component's calibration maximum of its "
           f"CUSUM" + (f" or of its {100 * settings['persist_quantile']:g}th percentile over "
                        f"{settings['persist_s']:g} s (not the touch sensors)" if settings["persist_s"] else "")
           + (f"; torso only, also when a foot has not touched for {settings['silence_margin']:g} x its longest "
              "intact silence" if settings.get("silence_margin") else "")
           + ").", "",
           "False alarms on intact episodes: " + "; ".join(
               f"{s}: {v['alarms']} of {v['episodes']} ({100 * v['rate']:.1f} %)" for s, v in false_alarms.items()),
           "", "| noise | sensors | detected | within 1 s | worst delay (s) | mean delay (s) | top-1 | top-3 |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
  for s in summary:
    lines.append(f"| {s['noise']} | {s['sensors']} | {s['detected']} / {s['faults']} | {s['within_1s']} | "
                 f"{delay(s['max_delay_s'])} | {delay(s['mean_delay_s'])} | {100 * s['top1']:.0f} % | "
                 f"{100 * s['top3']:.0f} % |")
  lines += ["", "| fault | noise | sensors | detected | delay (s) | diagnosis | top 3 |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
  for r in rows:
    mark = "" if r["diagnosis"] is None else (" (right)" if r["diagnosed_correctly"] else " (wrong)")
    lines.append(f"| {r['fault']} | {r['noise']} | {r['sensors']} | {'yes' if r['detected'] else 'no'} | "
                 f"{delay(r['detection_delay_s'])} | {r['diagnosis'] or '-'}{mark} | {', '.join(r['top3'])} |")
  return "\n".join(lines) + "\n"


TRANSFER_TARGET = 0.9  # issue 13: the plant reaches at least 0.9 of what the self-model promised


def transfer_at_target(rows: list[dict], target: float = TRANSFER_TARGET) -> dict:
  """How many of the recoveries evolved on the right hypothesis reach ``target`` transfer,
  from the GA's starts and from new ones, and the lowest of each (damage, run, ratio)."""
  right = [r for r in rows if r["diagnosed_correctly"] and r["run"] is not None]  # detected and recovered
  out = {"target": target, "recoveries": len(right)}
  for key, name in (("transfer_ratio", "starts"), ("transfer_ratio_new_starts", "new_starts")):
    vals = [r for r in right if r.get(key) is not None]
    low = min(vals, key=lambda r: r[key], default=None)
    out[f"measured_{name}"] = len(vals)  # a self-model that went nowhere gives no ratio
    out[f"at_target_{name}"] = sum(r[key] >= target for r in vals)
    out[f"lowest_{name}"] = None if low is None else {"damage": low["damage"], "run": low["run"],
                                                      "transfer_ratio": low[key]}
  return out


def deployed_transfer(rows: list[dict], target: float = TRANSFER_TARGET) -> dict:
  """The deployed run of each damage recovered on the right hypothesis (``deployed`` rows):
  how many reach ``target`` transfer from the GA's starts and from new ones, and each one's
  numbers."""
  chosen = [r for r in rows if r.get("deployed") and r["diagnosed_correctly"]]
  keys = ("damage", "run", "deploy_score_x", "model_distance_x", "plant_distance_x", "transfer_ratio",
          "plant_distance_x_new_starts", "transfer_ratio_new_starts")
  return {"target": target, "deploy_spread": rows[0].get("deploy_spread") if rows else None,
          "deployed": len(chosen),
          "at_target_starts": sum((r["transfer_ratio"] or 0) >= target for r in chosen),
          "at_target_new_starts": sum((r["transfer_ratio_new_starts"] or 0) >= target for r in chosen),
          "rows": [{k: r[k] for k in keys} for r in chosen]}


def _deployed_line(d: dict) -> str:
  if not d["deployed"]:
    return "No recovery on the right hypothesis was deployed."
  how = (f"the run whose worst distance over self-models drawn {100 * d['deploy_spread']:g} % off is the largest"
         if d["deploy_spread"] else "the run that goes farthest in the self-model")
  # A transfer is None where the self-model went nowhere.
  each = "; ".join(f"{r['damage']} run {r['run']}: transfer {_num(r['transfer_ratio'])}, from new starts "
                   f"{_num(r['transfer_ratio_new_starts'])} ({r['plant_distance_x']:.3f} m on the plant)"
                   for r in d["rows"])
  return (f"Deployed ({how}; chosen without the plant): {d['at_target_starts']} of {d['deployed']} at "
          f"{d['target']:g} or more, from new starts {d['at_target_new_starts']} of {d['deployed']}. {each}.")


def _target_line(t: dict) -> str:
  if not t["recoveries"]:
    return f"No recovery was evolved on the right hypothesis: transfer target {t['target']:g} not measured."

  def low(name):
    lo = t[f"lowest_{name}"]
    return "-" if lo is None else f"lowest {lo['transfer_ratio']:.3f}, {lo['damage']} run {lo['run']}"
  return (f"Transfer of at least {t['target']:g} (the target) for {t['at_target_starts']} of {t['measured_starts']} "
          f"recoveries evolved on the right hypothesis ({low('starts')}); from new starts "
          f"{t['at_target_new_starts']} of {t['measured_new_starts']} ({low('new_starts')}).")


def closed_loop_markdown(rows: list[dict], plant_intact: float, model_intact: float,
                         plant_intact_new: float) -> str:
  """One row per damage: detection, diagnosis, and the recovered controllers in the
  self-model and on the plant (mean +- std over runs)."""
  def stat(key, group, pct=False):
    vals = [r[key] for r in group if r[key] is not None]
    if not vals:
      return "-"
    m, s = float(np.mean(vals)), float(np.std(vals))
    return f"{100 * m:.1f} %" if pct else f"{m:.3f} ± {s:.3f}"

  starts = rows[0]["starts"] if rows else 1
  others = f"{starts - 1} perturbed {'one' if starts == 2 else 'ones'}"
  where = ("from the model's own start" if starts == 1 else
           f"each the mean over the {starts} start poses the GA scored on (the model's own and {others})"
           if not rows[0].get("resample_starts") else
           f"each the mean over the model's own start and the {others} the GA scored its first "
           f"population on (it drew {starts - 1} new every generation)")
  if rows and rows[0].get("lock_noise_deg"):
    where += ("; in the self-model's perturbed starts a locked joint was seized within "
              f"±{rows[0]['lock_noise_deg']:g} deg of the diagnosed angle, on the plant at its true one")
  lines = [f"Closed loop: intact gait {model_intact:.3f} m in the self-model, {plant_intact:.3f} m on the plant "
           f"({plant_intact_new:.3f} m from new starts). Recovery evolved in the self-model built from the "
           "diagnosis; the same controllers then run on the genuinely damaged plant. Self-model and plant "
           f"distances {where}; transfer = plant / self-model. New starts: the plant from "
           "randomised starts the GA never saw (every hinge and the torso yaw within 1 degree), against the "
           "intact gait from the same starts; their transfer is the plant's mean over them against the "
           "self-model's.", "",
           "| damage | detected | delay (s) | diagnosis | self-model (m) | plant (m) | transfer | recovery ratio "
           "| plant, new starts (m) | recovery ratio, new starts | transfer, new starts |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
  for damage in dict.fromkeys(r["damage"] for r in rows):
    group = [r for r in rows if r["damage"] == damage]
    first = group[0]
    delay = "-" if first["detection_delay_s"] is None else f"{first['detection_delay_s']:.2f}"
    diag = "-" if first["diagnosis"] is None else (
        first["diagnosis"] + (" (right)" if first["diagnosed_correctly"] else " (wrong)"))
    lines.append(f"| {damage} | {'yes' if first['detected'] else 'no'} | {delay} | {diag} | "
                 f"{stat('model_distance_x', group)} | {stat('plant_distance_x', group)} | "
                 f"{stat('transfer_ratio', group)} | {stat('recovery_ratio', group, pct=True)} | "
                 f"{stat('plant_distance_x_new_starts', group)} | "
                 f"{stat('recovery_ratio_new_starts', group, pct=True)} | {stat('transfer_ratio_new_starts', group)} |")
  lines += ["", _target_line(transfer_at_target(rows)), "", _deployed_line(deployed_transfer(rows))]
  return "\n".join(lines) + "\n"
