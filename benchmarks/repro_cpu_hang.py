"""Reproducer of the XLA:CPU hang (jaxlib 0.10.2, 2-core machine): never finishes.

    timeout 300 python benchmarks/repro_cpu_hang.py 8   # hangs: 8 scenarios x 2 runs x 8 offspring
    timeout 300 python benchmarks/repro_cpu_hang.py 4   # finishes: population 8 (4 offspring)

Compilation ends, then the first generation chunk waits forever with every XLA thread
idle. The plain rollout at the same shape finishes; see README "Known issues".
"""

import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mjx_recover.config import Config  # noqa: E402
from mjx_recover.experiments.intact import Intact  # noqa: E402
from mjx_recover.sim import damage as dmg  # noqa: E402
from mjx_recover.experiments import recovery  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402

offspring = int(sys.argv[1]) if len(sys.argv) > 1 else 8
robot = load_robot()
cfg = Config(population=2 * offspring, generations=2, chunk=1, episode_seconds=2.0, recovery_runs=2)
intact = Intact(np.zeros(32, np.float32), np.zeros((100, 2), np.float32), 1.0)
t = time.perf_counter()
recovery.recover(robot, cfg, intact, dmg.amputations(robot), progress=lambda p: print(p, flush=True))
print(f"finished in {time.perf_counter() - t:.0f} s")
