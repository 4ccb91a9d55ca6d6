"""Detection and diagnosis of every single fault under settings of the fault diagnosis,
the noisy level only, each sensor set's totals on one line.

    python benchmarks/torso_diagnosis.py INTACT_DIR --seeds 13 --episodes 50 \
        default torso_resync_every=1,torso_onset_s=0.0 ...

Each setting is ``default`` (the DiagnosisConfig defaults) or comma-separated
``name=value`` pairs of :class:`mjx_recover.config.DiagnosisConfig`. The same seed draws the
same plant episodes under every setting (paired), on the C MuJoCo self-model. Unlike
``--experiment detect`` it runs the noisy level only, so its random draws, hence its
numbers, are not that command's.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import time

import numpy as np


def main():
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("intact", type=pathlib.Path, help="a results folder with intact.npz")
  ap.add_argument("settings", nargs="+")
  ap.add_argument("--seeds", default="13")
  ap.add_argument("--episodes", type=int, default=50, help="intact calibration (and as many hold-out) episodes")
  ap.add_argument("--mismatch", type=float, default=0.0)
  args = ap.parse_args()
  from mjx_recover.config import Config
  from mjx_recover.experiments import detect
  from mjx_recover.sim import damage as dmg
  from mjx_recover.sim.robot import load_robot
  from mjx_recover.storage import report
  robot = load_robot()
  with np.load(args.intact / "intact.npz") as f:
    genome = f["genome"]
  for setting in args.settings:
    pairs = [] if setting == "default" else [kv.split("=") for kv in setting.split(",")]
    changes = {k: type(getattr(Config().faults.diagnosis, k))(float(v)) for k, v in pairs}
    for seed in (int(s) for s in args.seeds.split(",")):
      cfg = Config(seed=seed, backend="mujoco")
      trials = dataclasses.replace(cfg.faults, intact_episodes=args.episodes, mismatch=args.mismatch,
                                   diagnosis=dataclasses.replace(cfg.faults.diagnosis, **changes))
      t = time.perf_counter()
      res = detect.diagnose(robot, dataclasses.replace(cfg, faults=trials), genome, dmg.single_faults(robot),
                            levels=("noise",))
      for total in report.diagnosis_summary(res.rows):  # one per sensor set (one noise level)
        sensors, n = total["sensors"], total["faults"]
        rows = [r for r in res.rows if r["sensors"] == sensors]
        lost = report.diagnosis_summary([r for r in rows if r["fault"].startswith("lost")])[0]
        wrong = [f"{r['fault']}->{r['diagnosis']}" for r in rows if r["detected"] and not r["diagnosed_correctly"]]
        print(f"{setting} seed {seed} {sensors}: detected {total['detected']}/{n}, within 1 s {total['within_1s']} "
              f"(amputations {lost['within_1s']}/{lost['faults']}), top-1 {round(total['top1'] * n)}, "
              f"top-3 {round(total['top3'] * n)}, false alarms {res.false_alarms[sensors]['alarms']}/{args.episodes}; "
              f"wrong: {' '.join(wrong)}", flush=True)
      print(f"  {time.perf_counter() - t:.0f} s", flush=True)


if __name__ == "__main__":
  main()
