"""Every experiment on a second robot: knees whose range excludes 0 deg and longer shins.

The robot is written inline from the corner robot (same description, so the same names):
nothing in the package may assume our leg lengths or that 0 is a legal joint angle (a seized joint,
a start pose, a lock hypothesis). Each experiment runs at a tiny size on the C backend.
"""

import json

import numpy as np
import pytest
from conftest import TINY_ARGS

from mjx_recover import cli
from mjx_recover.sim.robot import CORNER_XML, load_robot

SMALL = [*TINY_ARGS, "--generations", "2", "--processes", "1"]
PLANT = ["--intact-episodes", "4", "--fault-time", "0.5", "--diagnosis-window", "0.5", "--torso-window", "0.5",
         "--watch", "1"]


@pytest.fixture(scope="module")
def other(tmp_path_factory):
  """The second robot's MJCF and the main job on it (intact gait, detection, Table 2 of a
  hip and a knee: ``--joints``)."""
  tmp = tmp_path_factory.mktemp("other_robot")
  text = CORNER_XML.read_text()
  assert text.count('range="-70 70"') == 4 and text.count('pos="0 0 -0.14" size="0.035"') == 4
  text = text.replace('range="-70 70"', 'range="30 70"')  # knees bent forward, never straight
  text = text.replace('fromto="0 0 0  0 0 -0.14" mass="0.15"', 'fromto="0 0 0  0 0 -0.18" mass="0.18"')
  text = text.replace('pos="0 0 -0.14" size="0.035"', 'pos="0 0 -0.18" size="0.035"')  # the feet
  xml = tmp / "long_shins.xml"
  xml.write_text(text)
  xml.with_suffix(".json").write_bytes(CORNER_XML.with_suffix(".json").read_bytes())
  main = tmp / "main"
  assert cli.main(["--xml", str(xml), "--out", str(main), *SMALL, *PLANT, "--joints", "knee_front_left,1"]) == 0
  return xml, main


def summary(folder):
  return json.loads((folder / "summary.json").read_text())


def test_the_main_job_runs_on_another_robot(other):
  xml, main = other
  s = summary(main)
  robot = load_robot(xml)
  assert s["intact"]["robot"] == robot.fingerprint() != load_robot().fingerprint()
  assert [r["damage"] for r in s["table2"]] == ["lost:1", "lost:5"]
  assert all(np.isfinite(r["mean_distance_x"]) for r in s["table2"])
  assert s["detection"]["plant"]["summary"][0]["faults"] == 2  # the plant breaks the same two


@pytest.mark.parametrize("experiment,flags", [
    ("recover", ["--damage", "5"]),
    ("upper-bound", ["--damage", "1", "--population", "4", "--recovery-runs", "1"]),
    ("repertoire", ["--repertoire-batch", "16", "--repertoire-iterations", "1"]),
    ("detect", ["--scenarios", "lost:1,locked:5,limp:6", *PLANT]),
    ("closed-loop", ["--damage", "lost:1", "--chunk", "1", *PLANT, "--intact-episodes", "10"]),
])
def test_each_experiment_runs_on_another_robot(other, tmp_path, experiment, flags):
  xml, main = other
  out = tmp_path / experiment
  assert cli.main(["--experiment", experiment, "--xml", str(xml), "--intact", str(main), "--out", str(out),
                   *SMALL, *flags]) == 0
  s = summary(out)
  assert s["experiment"] == experiment
  if experiment == "detect":  # the seized knee's angle, as the plant held it, lies in its range
    (row,) = [r for r in s["fault_diagnosis"]["rows"] if r["fault"] == "locked:5" and r["noise"] == "noise"
              and r["sensors"] == "all"]
    assert 30 <= float(row["true_damage"].split(":")[2]) <= 70, row
  if experiment == "closed-loop":  # detected, recovered in the self-model, run on the plant
    rows = s["closed_loop"]  # one a recovery run
    assert len(rows) == 2 and all(r["detected"] and r["diagnosis"] == "lost:1" for r in rows), rows
    assert all(np.isfinite(r["transfer_ratio"]) and r["plant_distance_x"] > 0 for r in rows), rows
