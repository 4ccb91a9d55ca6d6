"""GIFs of the intact, damaged and recovered gaits, and the paper's Fig. 8 frame strips.
Impure: renders off-screen (EGL or OSMesa) and writes files."""

from __future__ import annotations

import sys

import numpy as np

from mjx_recover.config import Config
from mjx_recover.experiments.context import RunContext
from mjx_recover.sim import damage as dmg
from mjx_recover.sim import render
from mjx_recover.sim.robot import Robot

SECONDS, FPS = 4.0, 10.0


def tag(damage: dmg.Damage) -> str:
  """A damage's name as a file name part (``lost_5``, ``limp_3+weak_2_0.5``)."""
  return damage.name.replace(":", "_").replace(",", "+")


def write(ctx: RunContext, robot: Robot, cfg: Config, intact, rec=None) -> None:
  """GIFs of the intact gait, and per damage of the intact and the best recovered
  controller on the damaged body, with a Fig. 8 strip; a warning if GL is missing."""
  seconds = min(SECONDS, cfg.episode_seconds)

  def film(damage, genome):
    return render.frames(robot, damage, genome, cfg.controller, cfg.episode, fps=FPS, seconds=seconds)

  try:
    gait = film(dmg.INTACT, intact.genome)
  except render.RenderError as e:
    print(f"warning: no videos: {e}", file=sys.stderr)
    return
  render.write_gif(ctx.out / "video_intact.gif", gait, FPS)
  for i, damage in enumerate(rec.damages if rec is not None else []):
    name = tag(damage)
    damaged = film(damage, intact.genome)
    recovered = film(damage, rec.genomes[i, int(np.argmin(rec.error[i]))])
    render.write_gif(ctx.out / f"video_damaged_{name}.gif", damaged, FPS)
    render.write_gif(ctx.out / f"video_recovered_{name}.gif", recovered, FPS)
    render.strips_png(ctx.out / f"fig8_frames_{name}.png", {
        "intact body, intact controller": gait, f"{damage.name}, intact controller": damaged,
        f"{damage.name}, recovered controller": recovered})
  ctx.say(f"videos: {ctx.out}/video_*.gif, fig8_frames_*.png")
