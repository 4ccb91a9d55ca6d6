"""Shared fixtures: one robot, one tiny configuration and one evaluator per session.

Compiling an MJX program takes 15-25 s on a 2-core CPU, so the suite keeps the number
of distinct programs small: tests share the session evaluator's compiled programs, and
JAX's persistent compilation cache (in a session temp folder) lets the CLI's identical
programs load instead of compiling again.
"""

import contextlib
import fcntl
import os
import tempfile

# One cache for the whole test run, shared by the pytest-xdist workers (their run id is
# the same), so that a program one worker compiled or stored the other loads.
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID")
_CACHE = (os.path.join(tempfile.gettempdir(), f"mjx_recover_test_cache_{_RUN}") if _RUN
          else tempfile.mkdtemp(prefix="mjx_recover_test_cache_"))
os.makedirs(_CACHE, exist_ok=True)
os.environ.setdefault("MJX_RECOVER_CACHE_DIR", _CACHE)

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["MJX_RECOVER_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

from mjx_recover.config import Config  # noqa: E402
from mjx_recover.evolution import evaluators  # noqa: E402
from mjx_recover.sim import mujoco_backend  # noqa: E402
from mjx_recover.sim.robot import load_robot  # noqa: E402

mujoco_backend.keep_pools()  # one C MuJoCo pool per test worker, as one per CLI run

# 2 s episodes (100 control steps, one per sample), 8 genomes, 4 generations in chunks of 2.
TINY = dict(population=8, generations=4, chunk=2, episode_seconds=2.0, recovery_runs=2)


def c_distance(robot, damage: str, genome, model_error=None, qpos=None) -> float:
  """Distance along +X of ``genome`` (tiny episodes) on the damaged body, re-simulated in C MuJoCo
  (with ``model_error``'s parameters, from ``qpos``, if given)."""
  from mjx_recover.sim import damage as dmg
  from mjx_recover.sim.rollout import Layout
  cfg = Config(**TINY)
  sc = dmg.scenario(robot, dmg.parse(damage, robot), qpos=qpos, model_error=model_error,
                    fields=dmg.FIELDS + (dmg.ERROR_FIELDS if model_error else ()))
  m = mujoco_backend.scenario_model(robot.mj_model, sc.fields)
  traj = mujoco_backend.rollout(m, genome, layout=Layout.of(robot), controller=cfg.controller,
                                episode=cfg.episode, touch_mask=sc.touch_mask, qpos=np.asarray(sc.data0.qpos))
  return float(traj.displacement[0])


TINY_ARGS = ["--population", "8", "--generations", "4", "--chunk", "2", "--episode-seconds", "2",
             "--recovery-runs", "2", "--checkpoint-every", "2"]
# The main job (intact gait, detection, Table 2): its detection on the plant calibrates on
# 10 intact episodes instead of 100 and watches 1 s after the fault instead of 3 (the
# programs compile once per test run).
PIPELINE_ARGS = [*TINY_ARGS, "--intact-episodes", "10", "--watch", "1"]


# The long test files, longest first; the rest follow in pytest's order. With
# --dist loadfile and --no-loadscope-reorder (pyproject.toml) the workers take files in
# this order: meant so that the two end together, that the two files that start
# processes of their own (the devices and the kill/resume tests) run one after the other,
# and that in the fast loop (-m "not slow") one worker runs test_other_robot.py, which
# makes its own main job, while the other makes the session's pipeline run that
# test_diagnosis.py and test_checkpoint.py both wait for.
LONG_FILES = ("cli/test_devices.py", "evolution/test_evolve.py", "cli/test_notebooks.py",
              "faults/test_diagnosis.py", "cli/test_other_robot.py", "storage/test_checkpoint.py",
              "cli/test_install.py", "storage/test_programs.py", "sim/test_rollout.py", "sim/test_warp.py")


def pytest_collection_modifyitems(config, items):
  def rank(item):
    path = item.nodeid.split("::")[0].removeprefix("tests/")
    return LONG_FILES.index(path) if path in LONG_FILES else len(LONG_FILES)
  items.sort(key=rank)  # stable: tests keep their order within a file


@pytest.fixture(scope="session")
def robot():
  return load_robot()


@pytest.fixture(scope="session")
def tiny_cfg():
  return Config(**TINY)


@contextlib.contextmanager
def _locked(path):
  """An exclusive lock on ``path`` (a file), across the test run's processes."""
  with open(path, "w") as f:
    fcntl.flock(f, fcntl.LOCK_EX)
    try:
      yield
    finally:
      fcntl.flock(f, fcntl.LOCK_UN)


@pytest.fixture(scope="session")
def pipeline_run(tmp_path_factory):
  """The default pipeline (intact gait, detection, Table 2) at a tiny size, uninterrupted;
  made once per test run and read by every worker (tests must not change it).

  On this CPU-only machine the default backend is C MuJoCo (the process pool).
  """
  from mjx_recover import cli
  root = tmp_path_factory.getbasetemp().parent if _RUN else tmp_path_factory.getbasetemp()
  out = root / "shared_pipeline_run"
  with _locked(root / "shared_pipeline_run.lock"):
    if not (out / "summary.json").exists() or "wall_s" not in (out / "summary.json").read_text():
      assert cli.main(["--out", str(out), "--overwrite", *PIPELINE_ARGS]) == 0
  return out


# The session evaluator's rollouts of one scenario run in pieces of a generation of 3 runs
# x 4 offspring (tests/evolution evolves 3 runs): one program for every test that uses it.
SESSION_BLOCK = 3 * (TINY["population"] - TINY["population"] // 2)


@pytest.fixture(scope="session")
def intact_evaluator(robot, tiny_cfg):
  ev = evaluators.Evaluator(robot, tiny_cfg, "distance_x")
  ev.block = SESSION_BLOCK
  return ev


class CompileCounter:
  """Records the name of every XLA backend compilation (persistent-cache hits do not count)."""

  def __init__(self):
    self.names = []
    jax.monitoring.register_event_duration_secs_listener(self._on_event)

  def _on_event(self, event, duration, **kwargs):
    if event == "/jax/core/compile/backend_compile_duration":
      self.names.append(kwargs.get("fun_name", "?"))

  @property
  def count(self):
    return len(self.names)


@pytest.fixture(scope="session")
def compile_counter():
  return CompileCounter()


def c_open_loop(model, ctrl):
  """(T, nq) qpos of C MuJoCo (``mujoco.mj_step``) from rest under open-loop controls (T, nu)."""
  import mujoco
  import numpy as np
  d = mujoco.MjData(model)
  mujoco.mj_forward(model, d)
  out = []
  for c in ctrl:
    d.ctrl[:] = c
    mujoco.mj_step(model, d)
    out.append(d.qpos.copy())
  return np.array(out)
