"""Headless rendering: frames that show the robot and move, GIFs that decode, and a clean
warning (not a crash) where there is no OpenGL."""

import numpy as np
import pytest
from conftest import TINY, TINY_ARGS
from PIL import Image

from mjx_recover import cli
from mjx_recover.sim import damage as dmg
from mjx_recover.config import Config
from mjx_recover.sim import render


@pytest.fixture(scope="module")
def walk(robot):
  cfg = Config(**TINY)
  genome = np.random.default_rng(3).uniform(-1, 1, 32)
  return cfg, genome, render.frames(robot, dmg.INTACT, genome, cfg.controller, cfg.episode, fps=10, seconds=1.0)


def test_frames_show_the_robot_moving(walk):
  cfg, genome, video = walk
  assert video.shape == (11, 240, 320, 3) and video.dtype == np.uint8
  assert all(f.std() > 10 for f in video)  # not blank: floor, sky and robot
  assert np.abs(video[-1].astype(int) - video[0]).mean() > 1  # the gait moves
  assert np.abs(np.diff(video.astype(int), axis=0)).mean(axis=(1, 2, 3)).min() > 0


def test_a_lost_segment_is_not_drawn(robot, walk):
  cfg, genome, video = walk
  lost = render.frames(robot, dmg.parse("2", robot), genome, cfg.controller, cfg.episode, fps=10, seconds=0.0)
  assert np.abs(lost[0].astype(int) - video[0]).mean() > 0.5  # the whole front-right leg is gone


def test_gif_and_strip_are_written_and_decode(walk, tmp_path):
  _, _, video = walk
  render.write_gif(tmp_path / "a.gif", video, fps=10)
  gif = Image.open(tmp_path / "a.gif")
  assert gif.n_frames == len(video) and gif.size == (320, 240)
  render.strips_png(tmp_path / "s.png", {"one": video, "two": video[::-1]}, count=4)
  png = Image.open(tmp_path / "s.png")
  assert png.width >= 4 * 320 * 0.9 and png.height > 2 * 240


def test_video_flag_writes_gifs_and_degrades_without_gl(tmp_path, monkeypatch, capsys):
  out = tmp_path / "intact"
  assert cli.main(["--out", str(out), "--experiment", "intact", "--video", *TINY_ARGS]) == 0
  assert Image.open(out / "video_intact.gif").n_frames > 10

  def no_gl(*args, **kwargs):
    raise RuntimeError("no EGL display")

  monkeypatch.setattr(render.mujoco, "Renderer", no_gl)
  out2 = tmp_path / "intact_no_gl"
  capsys.readouterr()
  assert cli.main(["--out", str(out2), "--experiment", "intact", "--video", *TINY_ARGS]) == 0
  err = capsys.readouterr().err
  assert "warning: no videos: cannot render off screen" in err and "Traceback" not in err
  assert not list(out2.glob("*.gif")) and (out2 / "summary.json").exists()
