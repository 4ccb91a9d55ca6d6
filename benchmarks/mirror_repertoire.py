"""Writes a repertoire folder whose archive holds another's elites and their left-right
mirror images, for seeding recovery (``--recovery-init repertoire --repertoire OUT``).

    python benchmarks/mirror_repertoire.py SRC OUT

On a robot that is its own mirror image (:meth:`Robot.turn` with ``mirror=True``), an
elite relabelled by the mirror (:func:`controller.move_legs`) walks the mirrored path on the
intact body, as far along +X, with its feet's duty factors swapped left for right; so the
mirror doubles the repertoire without simulating anything. The archive written is SRC's
cells followed by their images (fitness kept, descriptors' feet permuted): a list of elites
to seed from, not a grid (``--experiment repertoire`` does not read it). ``summary.json``
and ``run.json`` are copied from SRC; OUT must not exist.
"""

from __future__ import annotations

import json
import pathlib
import shutil
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mjx_recover.config import Config  # noqa: E402
from mjx_recover.evolution import repertoire as rp  # noqa: E402
from mjx_recover.sim import controller as ctl  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402
from mjx_recover.storage import results as rs  # noqa: E402


def mirrored(src: pathlib.Path, out: pathlib.Path) -> int:
  """Writes OUT from SRC; returns the elites written."""
  summary = json.loads((src / "summary.json").read_text())
  cfg = Config.from_dict(summary["config"])
  robot = load_robot(cfg.xml)
  turn = robot.turn(0, mirror=True)
  archive, bins = rp.load(src / "repertoire.npz")
  genomes, fitness, descriptors = (np.asarray(a) for a in (archive.genomes, archive.fitness, archive.descriptors))
  filled = np.isfinite(fitness)
  images = ctl.move_legs(genomes, turn.feet, turn.joints, cfg.controller)  # empty cells stay empty by their fitness
  moved = np.empty_like(descriptors)
  moved[:, list(turn.feet)] = descriptors  # foot i's duty factor is foot feet[i]'s in the image
  out.mkdir(parents=True, exist_ok=False)
  rs.write_npz(out / "repertoire.npz", genomes=np.concatenate([genomes, images]),
               fitness=np.concatenate([fitness, fitness]), descriptors=np.concatenate([descriptors, moved]),
               coverage=np.zeros(1), best=np.zeros(1), bins=np.int32(bins))
  for name in ("summary.json", "run.json"):
    if (src / name).exists():
      shutil.copy(src / name, out / name)
  return int(2 * filled.sum())


if __name__ == "__main__":
  if len(sys.argv) != 3:
    sys.exit(__doc__.split("\n\n")[1])
  try:
    n = mirrored(pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]))
  except (OSError, ValueError) as e:  # a missing SRC, an OUT that exists, a robot that is not its own image
    sys.exit(f"error: {e}")
  print(f"wrote {sys.argv[2]}/repertoire.npz: {n} elites (the source's and their mirror images)")
