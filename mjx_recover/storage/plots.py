"""Matplotlib figures of the paper (Figs. 4, 6, 7) and of evolution. Host-side, impure.

Each function draws into a new figure, saves it as PNG when ``path`` is given, and
returns the figure (so notebooks can show it). Every figure reads on its own: axes with
units, legends outside the data, and a caption line under it saying what is plotted.
"""

from __future__ import annotations

import pathlib
from typing import Optional, Sequence

import matplotlib.pyplot as plt  # headless machines fall back to Agg by themselves
import numpy as np


def _finish(fig, path: Optional[pathlib.Path], caption: Optional[str] = None):
  if caption:
    fig.text(0.01, 0.005, caption, fontsize=7, color="0.3", ha="left", va="bottom", wrap=True)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
  else:
    fig.tight_layout()
  if path is not None:
    fig.savefig(path, dpi=110)
    plt.close(fig)
  return fig


def _intention(ax, xy: np.ndarray):
  span = max(float(np.ptp(xy[:, 0])), 0.2)
  ax.annotate("", xy=(span * 0.6, 0), xytext=(0, 0),
              arrowprops=dict(arrowstyle="->", color="red", lw=2))
  ax.text(span * 0.3, 0, "intention (+X)", color="red", va="bottom", ha="center", fontsize=8)


def baseline_trajectory(xy: np.ndarray, distance_x: float, path=None):
  """Fig. 4a: the intact torso path (dotted) and the intention arrow along +X.

  Args:
    xy: (samples, 2) torso positions relative to the start.
    distance_x: distance along +X, for the title.
  """
  fig, ax = plt.subplots(figsize=(6, 4.5))
  pts = np.vstack([[0.0, 0.0], xy])
  ax.plot(pts[:, 0], pts[:, 1], ":", color="k", lw=1.5, label="intact gait")
  ax.plot(*pts[-1], "ko", ms=4)
  _intention(ax, pts)
  ax.set(xlabel="x (m)", ylabel="y (m)", title=f"Baseline trajectory: {distance_x:.2f} m along +X")
  ax.set_aspect("equal", adjustable="datalim")
  ax.legend(loc="best", fontsize=8)
  ax.grid(alpha=0.3)
  return _finish(fig, path, "The torso's path seen from above (dotted), from the start (0, 0); the dot is its end.")


def trajectories(baseline_xy: np.ndarray, curves: dict[str, np.ndarray], title: str, path=None):
  """Fig. 4b style: several torso paths (solid) against the dotted intact baseline."""
  fig, ax = plt.subplots(figsize=(6.5, 5))
  ax.plot(*np.vstack([[0, 0], baseline_xy]).T, ":", color="k", lw=2, label="intact")
  for name, xy in curves.items():
    ax.plot(*np.vstack([[0, 0], xy]).T, "-", lw=1.2, label=name)
  ax.set(xlabel="x (m)", ylabel="y (m)", title=title)
  ax.set_aspect("equal", adjustable="datalim")
  ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1), fontsize=7, borderaxespad=0)
  ax.grid(alpha=0.3)
  return _finish(fig, path, "Torso paths seen from above, each from its start (0, 0); dotted: the intact gait.")


def trajectory_panels(baseline_xy: np.ndarray, panels: dict[str, np.ndarray], title: str, path=None):
  """Fig. 6: one panel per scenario, each with its runs (R, samples, 2) against the baseline."""
  n = len(panels)
  cols = min(4, n)
  rows = -(-n // cols)
  fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.0 * rows), squeeze=False)
  for ax, (name, runs) in zip(axes.flat, panels.items()):
    ax.plot(*np.vstack([[0, 0], baseline_xy]).T, ":", color="k", lw=1.5, label="intact gait")
    for r, xy in enumerate(runs):
      ax.plot(*np.vstack([[0, 0], xy]).T, "-", lw=1, label=f"run {r + 1}")
    ax.set_title(name, fontsize=9)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
  for ax in axes[-1]:
    ax.set_xlabel("x (m)")
  for ax in axes[:, 0]:
    ax.set_ylabel("y (m)")
  for ax in list(axes.flat)[n:]:
    ax.axis("off")
  handles, labels = axes.flat[0].get_legend_handles_labels()
  fig.legend(handles, labels, loc="upper right", fontsize=7, ncol=min(len(labels), 6))
  fig.suptitle(title, x=0.02, ha="left")
  return _finish(fig, path, "One panel per damaged body: the torso paths of its recovery runs seen from above (solid), "
                            "each from its start (0, 0), against the intact gait (dotted).")


def gait_diagrams(touch: dict[str, np.ndarray], feet: Sequence[str], control_dt: float, path=None,
                  seconds: float | None = None, up: Optional[dict[str, np.ndarray]] = None,
                  episode_seconds: Optional[float] = None):
  """Fig. 7: which feet are down over time; one row of bars per foot, one panel per body.

  Args:
    touch: {label: (control_steps, feet) bool}.
    feet: foot names, in sensor order.
    control_dt: seconds per control step.
    seconds: show only the first this many seconds (default all).
    up: {label: (samples,) world z of the torso's up axis} for the panels to mark where the
      robot is upside down (shaded): a robot on its back has no foot down, which would read
      as an empty diagram. The samples span ``episode_seconds`` evenly.
  """
  fig, axes = plt.subplots(len(touch), 1, figsize=(8, 1.0 + 0.45 * len(feet) * len(touch)),
                           squeeze=False, sharex=True)
  for ax, (label, t) in zip(axes[:, 0], touch.items()):
    t = np.asarray(t, bool)
    if seconds is not None:
      t = t[: int(round(seconds / control_dt))]
    for i in range(t.shape[1]):
      down = np.flatnonzero(t[:, i])
      ax.broken_barh([(k * control_dt, control_dt) for k in down], (i - 0.4, 0.8), color="k")
    flipped = ""
    if up is not None and label in up and episode_seconds:
      z = np.asarray(up[label])
      dt = episode_seconds / len(z)
      spans = [(k * dt, dt) for k in np.flatnonzero(z < 0) if k * dt < t.shape[0] * control_dt]
      if spans:
        ax.broken_barh(spans, (-0.6, len(feet) + 0.2), color="tab:red", alpha=0.15, edgecolor="none")
        flipped = " (shaded: upside down)"
    ax.set_yticks(range(len(feet)), feet, fontsize=7)
    ax.set_ylim(-0.6, len(feet) - 0.4)
    ax.set_title(label + flipped, fontsize=9)
  axes[-1, 0].set_xlabel("time (s)")
  return _finish(fig, path, "Black: the foot's touch sensor reads contact (foot down). Shaded red: the torso is "
                            "upside down, when no foot can be down.")


def fitness_curves(curves: dict[str, np.ndarray], ylabel: str, title: str, path=None,
                   caption: Optional[str] = None):
  """Best fitness per generation, one line per label (arrays (generations,) or (generations, R):
  then the mean over the runs, and a band from the lowest to the highest run)."""
  fig, ax = plt.subplots(figsize=(6.5, 4))
  for name, c in curves.items():
    c = np.asarray(c)
    gens = np.arange(1, c.shape[0] + 1)
    if c.ndim == 2:
      mean = c.mean(axis=1)
      ax.plot(gens, mean, label=name)
      ax.fill_between(gens, c.min(axis=1), c.max(axis=1), alpha=0.15)
    else:
      ax.plot(gens, c, label=name)
  ax.set(xlabel="generation", ylabel=ylabel, title=title)
  ax.grid(alpha=0.3)
  ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1), fontsize=7, borderaxespad=0)
  bands = any(np.asarray(c).ndim == 2 for c in curves.values())
  return _finish(fig, path, caption or ("The best individual of each generation" + (
      ": the line is the mean over the runs, the band spans the lowest to the highest run." if bands else ".")))


def repertoire_grid(fitness: np.ndarray, bins: int, feet: Sequence[str], path=None):
  """The filled grid of a 4-D duty-factor repertoire as a 2-D heat map: rows are the first
  two feet's bins (nested), columns the last two's; colour = distance along +X."""
  dims = len(feet)
  if dims != 4:
    raise ValueError(f"the grid picture is drawn for 4 feet, not {dims}")
  grid = np.asarray(fitness, float).reshape((bins,) * 4).reshape(bins * bins, bins * bins)
  fig, ax = plt.subplots(figsize=(7, 6))
  im = ax.imshow(np.where(np.isfinite(grid), grid, np.nan), origin="lower", cmap="viridis",
                 extent=(0, bins * bins, 0, bins * bins))
  for k in range(1, bins):
    ax.axhline(k * bins, color="0.6", lw=0.6)
    ax.axvline(k * bins, color="0.6", lw=0.6)
  ticks = np.arange(bins) * bins + bins / 2
  labels = [f"{k / bins:.1f}-{(k + 1) / bins:.1f}" for k in range(bins)]
  ax.set_xticks(ticks, labels, fontsize=7)
  ax.set_yticks(ticks, labels, fontsize=7)
  ax.set_xlabel(f"duty factor {feet[2]} (blocks), {feet[3]} (within)")
  ax.set_ylabel(f"duty factor {feet[0]} (blocks), {feet[1]} (within)")
  filled = np.isfinite(grid).mean()
  ax.set_title(f"Repertoire: {int(np.isfinite(grid).sum())} of {grid.size} cells filled ({100 * filled:.0f} %)")
  fig.colorbar(im, ax=ax, label="distance along +X (m)")
  return _finish(fig, path)
