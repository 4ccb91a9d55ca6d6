"""Pictures of a gait: frames rendered headless with ``mujoco.Renderer``, a GIF, a strip.

The rollout is re-run in C MuJoCo (the same closed loop as
:func:`mjx_recover.mujoco_backend.rollout`) on the very model the C MuJoCo backend
evaluates (the scenario's field values), with the lost segment made transparent and the
model's ``track`` camera following the torso. So a run of the C backend is replayed
exactly; a run of the MJX backend is replayed by C MuJoCo, which agrees for about a
second before the chaotic gait parts the two (README, backends). Off screen
rendering needs OpenGL: ``MUJOCO_GL=egl`` (set by this package on a Linux machine
without a display; works with Mesa on CPU machines and on NVIDIA GPUs) or ``osmesa``.
Without it :class:`RenderError` says so in one line. Host-side, impure.
"""

from __future__ import annotations

import io
import pathlib
from typing import Optional

import mujoco
import numpy as np

from mjx_recover.sim import damage as dmg
from mjx_recover.sim import mujoco_backend as mb
from mjx_recover.sim.robot import Robot
from mjx_recover.sim.rollout import EpisodeConfig, Layout


class RenderError(RuntimeError):
  """Off-screen rendering is not available here; the message says why."""


def frames(robot: Robot, damage: dmg.Damage, genome: np.ndarray, controller, episode: EpisodeConfig,
           fps: float = 25.0, width: int = 320, height: int = 240, seconds: Optional[float] = None,
           camera: str = "track") -> np.ndarray:
  """(T, height, width, 3) uint8 frames of ``genome`` walking on the damaged body.

  Args:
    fps: frames per simulated second (rounded to whole control steps).
    seconds: render only the first ``seconds`` of the episode (default: all of it).
    camera: a camera of the MJCF (default the torso-tracking ``track``); -1 for the free camera.
  """
  sc = dmg.scenario(robot, damage)
  m = mb.scenario_model(robot.mj_model, sc.fields)
  m.geom_rgba[:] = dmg.damaged_mj_model(robot, damage).geom_rgba  # lost geoms transparent
  try:
    renderer = mujoco.Renderer(m, height, width)
  except Exception as e:  # noqa: BLE001 - every GL failure means the same to the user
    raise RenderError(f"cannot render off screen ({type(e).__name__}: {e}); install EGL or OSMesa "
                      "and set MUJOCO_GL=egl or MUJOCO_GL=osmesa") from None
  dt = episode.control_dt(m.opt.timestep)
  every = max(1, round(1.0 / (fps * dt)))
  last = episode.control_steps(m.opt.timestep) if seconds is None else round(seconds / dt)
  out = []
  scene_option = mujoco.MjvOption()
  scene_option.sitegroup[:] = 0  # sites (the touch sensors' volumes) would outlive a lost foot

  def capture(k: int, d: mujoco.MjData):
    if k % every == 0 and k <= last:
      renderer.update_scene(d, camera=camera, scene_option=scene_option)
      out.append(renderer.render().copy())

  try:
    mb.rollout(m, genome, layout=Layout.of(robot), controller=controller, episode=episode,
               touch_mask=sc.touch_mask, on_control_step=capture, qpos=np.asarray(sc.data0.qpos))
  finally:
    renderer.close()
  return np.stack(out)


def write_gif(path: pathlib.Path, video: np.ndarray, fps: float = 25.0) -> None:
  """Writes frames (T, H, W, 3) as a looping GIF, atomically."""
  from PIL import Image

  from mjx_recover.storage import results as rs
  images = [Image.fromarray(f) for f in video]
  buf = io.BytesIO()
  images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps),
                 loop=0, optimize=True)
  rs.write_bytes(path, buf.getvalue())


def strip(video: np.ndarray, count: int = 6) -> np.ndarray:
  """``count`` evenly spaced frames side by side (the paper's Fig. 8), (H, count * W, 3)."""
  idx = np.linspace(0, len(video) - 1, count).round().astype(int)
  return np.concatenate(list(video[idx]), axis=1)


def strips_png(path: pathlib.Path, rows: dict[str, np.ndarray], count: int = 6) -> None:
  """One labelled frame strip per entry (label -> frames), stacked, as a PNG."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  from mjx_recover.storage import results as rs
  images = [strip(v, count) for v in rows.values()]
  h, w = images[0].shape[:2]
  fig, axes = plt.subplots(len(images), 1, figsize=(w / 100, len(images) * (h / 100 + 0.3)), squeeze=False)
  for ax, (label, image) in zip(axes[:, 0], zip(rows, images)):
    ax.imshow(image)
    ax.set_title(label, fontsize=9, loc="left")
    ax.axis("off")
  fig.tight_layout()
  buf = io.BytesIO()
  fig.savefig(buf, format="png", dpi=100)
  plt.close(fig)
  from PIL import Image
  small = io.BytesIO()  # a 256-colour palette: a third of the size, same look for renders
  Image.open(buf).convert("RGB").quantize(256).save(small, format="PNG", optimize=True)
  rs.write_bytes(path, small.getvalue())
