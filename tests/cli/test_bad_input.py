"""Every bad input of the reliability issue: one line on stderr, exit 2, no traceback,
nothing written or changed. (An existing --out is in test_cli.py; --resume folders in
test_checkpoint.py.)

Each case runs ``cli.main`` in this process, with file descriptors 1 and 2 captured (so
a C library's or JAX's own warnings would count as lines too); one of them also runs as
``python -m mjx_recover.run``, to check the exit status a shell sees. A subprocess per
case cost ~6 s of interpreter start and imports each, ~130 s of the suite for 18 cases.
"""

import errno
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

from mjx_recover import cli
from mjx_recover.sim.robot import DEFAULT_XML
from mjx_recover.storage import results as rs


def robot_copy(tmp_path, edit):
  """The default MJCF and its description, copied, the MJCF text passed through ``edit``."""
  xml = tmp_path / "robot.xml"
  xml.write_text(edit(DEFAULT_XML.read_text()))
  shutil.copy(DEFAULT_XML.with_suffix(".json"), xml.with_suffix(".json"))
  return str(xml)


def no_touch_sensor(text):
  start = text.index("<touch")
  return text[:start] + text[text.index("/>", start) + 2:]


def without_description(tmp_path):
  """An MJCF copied alone, without the description beside it."""
  xml = tmp_path / "box.xml"
  xml.write_text(DEFAULT_XML.read_text())
  return str(xml)


def folder_of_controllers(tmp_path):
  """A folder with controllers for lost:5 (recovery.npz) beside a summary.json that is no run's."""
  folder = tmp_path / "controllers"
  folder.mkdir()
  (folder / "summary.json").write_text("{}")
  np.savez(folder / "recovery.npz", damages=np.array(["lost:5"]), genomes=np.zeros((1, 2, 32), np.float32))
  return folder


CASES = {
    "MJCF without a description": (lambda t: ["--xml", without_description(t)],
                                   f"the example is {DEFAULT_XML.with_suffix('.json')}"),
    "malformed XML": (lambda t: ["--xml", robot_copy(t, lambda s: s[: len(s) // 2])], "cannot load MJCF"),
    "MJCF that is a folder": (lambda t: ["--xml", str(t)], "is not a file"),
    "MJCF without a touch sensor": (lambda t: ["--xml", robot_copy(t, no_touch_sensor)], "which the MJCF lacks"),
    "MJCF without a joint": (lambda t: ["--xml", robot_copy(t, lambda s: s.replace(
        '<joint name="knee_rear_left"', '<joint name="x"').replace('joint="knee_rear_left"', 'joint="x"'))],
                             "which the MJCF lacks"),
    "unknown damage name": (lambda t: ["--experiment", "recover", "--damage", "tail"], "unknown joint 'tail'"),
    "unknown fault hypothesis": (lambda t: ["--experiment", "detect", "--scenarios", "lost:5,bent:2"],
                                 "each scenario is KIND:JOINT"),
    "negative sensor noise": (lambda t: ["--experiment", "detect", "--noise-position", "-0.01"],
                              "position_m must be a finite number >= 0"),
    "negative lock refinements": (lambda t: ["--experiment", "detect", "--lock-refinements", "-1"],
                                  "--lock-refinements must be a whole number >= 0"),
    "silence margin under 1": (lambda t: ["--experiment", "detect", "--silence-margin", "0.5"],
                               "--silence-margin must be 0 (off) or >= 1, got 0.5"),
    "unknown joint number": (lambda t: ["--experiment", "recover", "--damage", "9"], "9"),
    "unknown joint of Table 2": (lambda t: ["--joints", "1,9"], "unknown joint '9'"),
    "a joint of Table 2 twice": (lambda t: ["--joints", "5,knee_front_left"], "name one joint twice"),
    "Table 2's joints for one damage": (lambda t: ["--experiment", "recover", "--damage", "5", "--joints", "5"],
                                        "--joints goes with --experiment pipeline or table2"),
    "islands for a joint not recovered": (lambda t: ["--experiment", "table2", "--joints", "1,5", "--islands", "2:2"],
                                          "--islands names joint 2, which this run does not recover"),
    "islands of one search": (lambda t: ["--islands", "1:1"], "2 or more searches, got 1:1"),
    "islands not J:K": (lambda t: ["--islands", "1-2"], "--islands must be J:K pairs"),
    "islands for the upper bound": (lambda t: ["--experiment", "upper-bound", "--islands", "1:2"],
                                    "--islands splits a recovery's budget"),
    "population 0": (lambda t: ["--population", "0"], "population must be at least 2"),
    "population 1": (lambda t: ["--population", "1"], "population must be at least 2"),
    "generations 0": (lambda t: ["--generations", "0"], "generations must be at least 1"),
    "episode shorter than 100 samples": (lambda t: ["--episode-seconds", "0.5"],
                                         "needs a whole number of at least 100"),
    "missing MJCF": (lambda t: ["--xml", str(t / "nonexistent" / "robot.xml")], "robot MJCF not found"),
    "negative generations": (lambda t: ["--generations", "-3"], "generations must be at least 1"),
    "missing intact gait": (lambda t: ["--experiment", "recover", "--damage", "5", "--intact", str(t / "nowhere")],
                            "no readable intact gait there"),
    "starts 0": (lambda t: ["--starts", "0"], "starts must be at least 1"),
    "starts where nothing evolves": (lambda t: ["--experiment", "detect", "--starts", "4"],
                                     "--experiment detect evolves nothing"),
    "negative start noise": (lambda t: ["--start-noise", "-1"], "--start-noise must be a number of degrees"),
    "resampling one start": (lambda t: ["--resample-starts"], "it needs starts of 2 or more"),
    "lock noise on one start": (lambda t: ["--lock-noise", "0.2"], "it needs starts of 2 or more"),
    "seed runs from a folder without controllers": (
        lambda t: ["--experiment", "upper-bound", "--damage", "5", "--seed-runs", str(t)],
        "no readable controllers there"),
    "seed runs from a folder whose summary is not a run's": (
        lambda t: ["--experiment", "upper-bound", "--damage", "5", "--seed-runs", str(folder_of_controllers(t))],
        "holds no settings and intact gait of a run"),
    "seed runs beside a recovery": (lambda t: ["--experiment", "table2", "--seed-runs", str(t)],
                                    "--seed-runs goes with --experiment upper-bound"),
    "upright term on the upper bound": (lambda t: ["--experiment", "upper-bound", "--upright"],
                                        "--experiment upper-bound recovers nothing"),
    "deploy spread outside the closed loops": (lambda t: ["--deploy-spread", "0.1"],
                                               "--deploy-spread goes with the closed loops"),
    "deploy spread of 1": (lambda t: ["--experiment", "closed-loop", "--damage", "5", "--deploy-spread", "1"],
                           "--deploy-spread must be a fraction in [0, 1)"),
    "checkpoint interval 0": (lambda t: ["--checkpoint-every", "0"], "--checkpoint-every must be at least 1"),
    "process id alone": (lambda t: ["--process-id", "0"], "missing --coordinator, --num-processes"),
    "process id out of range": (lambda t: ["--coordinator", "localhost:1", "--num-processes", "2",
                                           "--process-id", "2"], "--process-id must be in 0..1"),
    "C MuJoCo over processes": (lambda t: ["--coordinator", "localhost:1", "--num-processes", "2",
                                           "--process-id", "0", "--backend", "mujoco"],
                                "--backend mujoco runs in one process"),
}


def inputs_of(case, tmp_path):
  """The case's arguments and a snapshot of the files they name."""
  inputs = tmp_path / "inputs"
  inputs.mkdir()
  args = CASES[case][0](inputs)
  return args, inputs, {p: p.read_bytes() for p in inputs.rglob("*") if p.is_file()}


def assert_refused(case, code, stderr, out, inputs, before):
  lines = stderr.strip().splitlines()
  assert code == 2, stderr
  assert len(lines) == 1 and lines[0].startswith("error: ") and CASES[case][1] in lines[0], stderr
  assert "Traceback" not in stderr
  assert not out.exists()
  assert {p: p.read_bytes() for p in inputs.rglob("*") if p.is_file()} == before


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_one_clear_line_and_writes_nothing(case, tmp_path, capfd):
  args, inputs, before = inputs_of(case, tmp_path)
  out = tmp_path / "out"
  code = cli.main(["--out", str(out), *args])
  assert_refused(case, code, capfd.readouterr().err, out, inputs, before)


def test_bad_input_exits_2_from_the_shell(tmp_path):
  case = "malformed XML"
  args, inputs, before = inputs_of(case, tmp_path)
  out = tmp_path / "out"
  proc = subprocess.run([sys.executable, "-m", "mjx_recover.run", "--out", str(out), *args],
                        capture_output=True, text=True, timeout=120)
  assert_refused(case, proc.returncode, proc.stderr, out, inputs, before)


def test_odd_population_is_handled_not_refused():
  from mjx_recover.config import Config
  cfg = Config(population=7)
  assert (cfg.ga.survivors, cfg.ga.offspring) == (3, 4)  # P // 2 survive, P - P // 2 are bred


def _failing(errno_, real, when=lambda *a: True):
  """``real`` (an os function) that raises OSError(errno_) where ``when(args)`` holds."""
  def call(*args, **kwargs):
    if when(*args):
      raise OSError(errno_, os.strerror(errno_))
    return real(*args, **kwargs)
  return call


def test_a_read_only_results_folder_is_one_line(tmp_path, capfd, monkeypatch):
  """A --out on a read-only file system (EROFS from mkdir; as root, chmod cannot make one)."""
  out = tmp_path / "ro" / "out"
  monkeypatch.setattr(pathlib.Path, "mkdir", _failing(errno.EROFS, pathlib.Path.mkdir))
  code = cli.main(["--out", str(out), "--quick"])
  lines = capfd.readouterr().err.strip().splitlines()
  assert code == 2 and len(lines) == 1, lines
  assert lines[0] == f"error: cannot make results folder {out}: Read-only file system"


def test_a_full_disk_is_one_line_and_keeps_the_earlier_results(tmp_path, capfd, monkeypatch):
  """A disk that fills up (ENOSPC when the data reaches it) while results are written:
  one line, exit 2, the earlier file whole and no temporary file left."""
  out = tmp_path / "out"
  out.mkdir()
  (out / "run.json").write_text("earlier")
  monkeypatch.setattr(rs.os, "fsync", _failing(errno.ENOSPC, os.fsync))
  code = cli.main(["--out", str(out), "--overwrite", "--quick"])
  lines = capfd.readouterr().err.strip().splitlines()
  assert code == 2 and len(lines) == 1, lines
  assert lines[0] == f"error: cannot write {out / 'run.json'}: No space left on device"
  assert [p.name for p in out.iterdir()] == ["run.json"] and (out / "run.json").read_text() == "earlier"
