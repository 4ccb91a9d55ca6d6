"""The run's edges: several processes, signals, the device, the compilation cache.
Host-side, impure."""

from __future__ import annotations

import argparse
import os
import signal
import sys
from typing import Callable, NamedTuple

import numpy as np

from mjx_recover.config import Config
from mjx_recover.sim.backends import resolve_backend


class Processes(NamedTuple):
  """Where this process stands among the processes of one run."""

  coordinator: str | None  # None: a single process, no jax.distributed
  count: int
  index: int

  @property
  def primary(self) -> bool:
    return self.index == 0


def processes_from(args: argparse.Namespace) -> Processes:
  """The multi-process flags (or their JAX_* environment variables), checked."""
  env = os.environ
  coordinator = args.coordinator or env.get("JAX_COORDINATOR_ADDRESS")
  raw = {"--num-processes": args.num_processes if args.num_processes is not None
         else env.get("JAX_NUM_PROCESSES"),
         "--process-id": args.process_id if args.process_id is not None else env.get("JAX_PROCESS_ID")}
  if coordinator is None and all(v is None for v in raw.values()):
    return Processes(None, 1, 0)
  missing = [flag for flag, v in {"--coordinator": coordinator, **raw}.items() if v is None]
  if missing:
    raise ValueError(f"several processes need --coordinator, --num-processes and --process-id; "
                     f"missing {', '.join(missing)}")
  try:
    count, index = int(raw["--num-processes"]), int(raw["--process-id"])
  except ValueError:
    raise ValueError(f"--num-processes and --process-id must be whole numbers, got "
                     f"{raw['--num-processes']!r} and {raw['--process-id']!r}") from None
  if count < 1 or not 0 <= index < count:
    raise ValueError(f"--process-id must be in 0..{count - 1} and --num-processes at least 1, "
                     f"got {index} of {count}")
  if ":" not in coordinator:
    raise ValueError(f"--coordinator must be HOST:PORT, got {coordinator!r}")
  return Processes(coordinator, count, index)


def start_processes(procs: Processes) -> None:
  """Joins the run's other processes (blocks until all have started)."""
  import jax
  jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU devices across processes
  jax.config.update("jax_enable_preemption_service", False)  # it would take SIGTERM from StopRequest
  jax.distributed.initialize(procs.coordinator, num_processes=procs.count, process_id=procs.index)


def agreed(stop) -> Callable[[], bool]:
  """``stop`` polled on every process, true when any is: all stop after the same chunk."""
  from jax.experimental import multihost_utils
  return lambda: bool(np.any(multihost_utils.process_allgather(np.array(stop()))))


class StopRequest:
  """SIGINT/SIGTERM handler: the first asks the run to stop after the current chunk
  (it then checkpoints and exits); a second one stops at once."""

  def __init__(self):
    self.signum = None
    self._previous = {}

  def install(self):
    for sig in (signal.SIGINT, signal.SIGTERM):
      self._previous[sig] = signal.signal(sig, self._handle)

  def uninstall(self):
    for sig, handler in self._previous.items():
      signal.signal(sig, handler)

  def _handle(self, signum, frame):
    if self.signum is not None:
      raise KeyboardInterrupt
    self.signum = signum
    print(f"\n{signal.Signals(signum).name}: stopping after the current chunk and writing a checkpoint "
          "(signal again to stop at once)", file=sys.stderr)

  def __call__(self) -> bool:
    return self.signum is not None


def device_line() -> str:
  import jax
  devices = jax.devices()
  hosts = f" over {jax.process_count()} processes" if jax.process_count() > 1 else ""
  return f"device: {devices[0].platform} ({devices[0].device_kind}) x{len(devices)}{hosts}"


def device_info() -> dict:
  import jax
  devices = jax.devices()
  return {"platform": devices[0].platform, "kind": devices[0].device_kind, "count": len(devices),
          "processes": jax.process_count()}


def versions() -> dict:
  import jax
  import mujoco

  import mjx_recover
  from importlib import metadata
  return {"jax": jax.__version__, "mujoco": mujoco.__version__,
          "mujoco_mjx": metadata.version("mujoco-mjx"), "mjx_recover": mjx_recover.__version__,
          "python": sys.version.split()[0]}


def primary() -> bool:
  """Whether this process writes the results (the only one, or process 0 of several)."""
  import jax
  return jax.process_index() == 0


def setup_compilation_cache(enabled: bool) -> str | None:
  """Turns on JAX's persistent compilation cache in a user cache folder; returns it."""
  import jax
  if not enabled or os.environ.get("MJX_RECOVER_NO_CACHE"):
    return None
  folder = os.environ.get("MJX_RECOVER_CACHE_DIR") or os.path.join(
      os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "mjx_recover", "jax")
  jax.config.update("jax_compilation_cache_dir", folder)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  return folder


def backend_line(cfg: Config) -> str:
  """The line that says which simulator runs the rollouts, and why."""
  import jax
  backend = resolve_backend(cfg.backend)
  if backend == "mujoco":
    why = "no accelerator: C MuJoCo is faster on CPU" if cfg.backend == "auto" else "asked for"
    return f"backend: mujoco (C MuJoCo over {cfg.processes or os.cpu_count()} processes; {why})"
  impl = "Warp" if backend == "mjx-warp" else "JAX"
  line = f"backend: {backend} (batched MuJoCo MJX, {impl} implementation"
  if cfg.backend != "auto" or jax.process_count() > 1:
    return line + ")"
  pool = cfg.processes or os.cpu_count() or 1
  return (line + ("; one NVIDIA GPU with warp" if backend == "mjx-warp" else "")
          + f"), per phase: a phase the C MuJoCo pool of {pool} processes runs faster (its small batches) "
          "runs there, the fault diagnosis' self-model too")
