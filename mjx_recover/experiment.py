"""Experiments as batched, compiled programs: scenarios x runs x population.

Every experiment evolves a stack of independent GA runs. Its arrays have leading axes
``(S, R)``: S damage scenarios (1 for the intact gait) and R independent runs, each with
its own PRNG stream. One generation of all of them is one jitted function; a chunk of
generations is that function under ``jax.lax.scan``. The host loop in :func:`evolve`
only runs chunks and reports progress through a callback.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjx_recover import controller as ctl
from mjx_recover import damage as dmg
from mjx_recover import fitness as fit
from mjx_recover import ga
from mjx_recover import programs
from mjx_recover import rollout as ro
from mjx_recover.robot import DEFAULT_XML, Robot, description_for

RECOVERY_INITS = ("random", "intact")
BACKENDS = ("auto", "mjx", "mujoco")


@dataclasses.dataclass(frozen=True)
class Config:
  """Every setting of an experiment: one source for the CLI, notebooks and tests.

  Defaults are the paper's (Table 1) with this package's robot and episode.
  """

  xml: str = str(DEFAULT_XML)
  seed: int = 0
  population: int = 50
  generations: int = 300
  runs: int = 1  # independent intact-gait runs; the best one is kept
  recovery_runs: int = 5  # independent recovery runs per damage scenario
  episode_seconds: float = 10.0
  control_substeps: int = 2
  crossover_rate: float = 0.9
  mutation_rate: float = 0.05
  mutation_sigma: float = 1.0
  clip: bool = True
  hidden: int = 0
  bias: bool = False
  oscillator_hz: float = 0.0
  touch_encoding: str = "binary"
  chunk: int = 10  # generations per compiled chunk (progress and checkpoint granularity)
  recovery_init: str = "random"  # "random" (the paper) or "intact" (seeded with the intact genome)
  backend: str = "auto"  # "mjx", "mujoco" (C MuJoCo process pool) or "auto" (see resolve_backend)
  processes: int = 0  # C MuJoCo pool size; 0: one per core
  unroll: int = 1  # MJX: control steps per compiled loop iteration (a speed knob)

  def __post_init__(self):
    for name in ("population", "generations", "runs", "recovery_runs", "chunk", "control_substeps",
                 "processes", "unroll"):
      value = getattr(self, name)
      if not isinstance(value, int) or isinstance(value, bool):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if self.population < 2:
      raise ValueError(f"population must be at least 2 (the GA needs two parents), got {self.population}")
    if self.generations < 1:
      raise ValueError(f"generations must be at least 1, got {self.generations}")
    for name in ("runs", "recovery_runs", "chunk", "unroll"):
      if getattr(self, name) < 1:
        raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
    if not self.episode_seconds > 0:
      raise ValueError(f"episode_seconds must be positive, got {self.episode_seconds}")
    if not 0 <= self.crossover_rate <= 1 or not 0 <= self.mutation_rate <= 1:
      raise ValueError("crossover_rate and mutation_rate must lie in [0, 1]")
    if self.recovery_init not in RECOVERY_INITS:
      raise ValueError(f"recovery_init must be one of {RECOVERY_INITS}, got {self.recovery_init!r}")
    if self.processes < 0:
      raise ValueError(f"processes must be 0 (one per core) or more, got {self.processes}")
    if self.backend not in BACKENDS:
      raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
    self.controller  # validates the architecture

  @property
  def controller(self) -> ctl.ControllerConfig:
    return ctl.ControllerConfig(hidden=self.hidden, bias=self.bias, oscillator_hz=self.oscillator_hz,
                                touch_encoding=self.touch_encoding)

  @property
  def episode(self) -> ro.EpisodeConfig:
    return ro.EpisodeConfig(seconds=self.episode_seconds, control_substeps=self.control_substeps)

  @property
  def ga(self) -> ga.GAConfig:
    return ga.GAConfig(population=self.population, generations=self.generations,
                       genome_size=self.controller.genome_size, clip=self.clip)

  @property
  def ga_params(self) -> ga.GAParams:
    return ga.GAParams(crossover_rate=self.crossover_rate, mutation_rate=self.mutation_rate,
                       mutation_sigma=self.mutation_sigma)

  def replace(self, **changes) -> Config:
    return dataclasses.replace(self, **changes)

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, raw: dict) -> Config:
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(raw) - known
    if unknown:
      raise ValueError(f"unknown config keys: {sorted(unknown)}")
    return cls(**raw)

  @classmethod
  def quick(cls, **changes) -> Config:
    """A small budget that finishes in about a minute on a 2-core CPU (C MuJoCo backend).

    With ``backend="mjx"`` on XLA:CPU keep the population at 8 or below for recovery:
    jaxlib 0.10.2 hangs on the recovery program with 8 scenarios x 2 runs x 8 offspring
    (README, known issues).
    """
    return cls(**{"population": 16, "generations": 10, "recovery_runs": 2, "episode_seconds": 4.0,
                  "chunk": 5, **changes})


class Stats(NamedTuple):
  """Per-generation statistics, each (S, R)."""

  best: jax.Array
  mean: jax.Array  # over finite fitnesses
  diverged: jax.Array  # offspring whose rollout went non-finite


def ask_all(states: ga.GAState, params: ga.GAParams, gcfg: ga.GAConfig) -> tuple[jax.Array, ga.GAState]:
  """:func:`ga.ask` of every (scenario, run): offspring (S, R, O, G)."""
  return jax.vmap(jax.vmap(ga.ask, in_axes=(0, None, None)), in_axes=(0, None, None))(states, params, gcfg)


def tell_all(states: ga.GAState, offspring: jax.Array, f: jax.Array) -> tuple[ga.GAState, Stats]:
  """:func:`ga.tell` of every (scenario, run), and the generation's statistics."""
  states = jax.vmap(jax.vmap(ga.tell))(states, offspring, f)
  finite = jnp.isfinite(states.fitness)
  mean = jnp.sum(jnp.where(finite, states.fitness, 0), -1) / jnp.maximum(jnp.sum(finite, -1), 1)
  return states, Stats(best=jnp.max(states.fitness, -1), mean=mean, diverged=jnp.sum(~jnp.isfinite(f), -1))


def initial_populations(keys: jax.Array, gcfg: ga.GAConfig, seed_genome: Optional[jax.Array]
                        ) -> tuple[jax.Array, jax.Array]:
  """Random populations (S, R, P, G) from (S, R) keys, and the keys that follow."""
  k_pop, k_next = jnp.moveaxis(jax.vmap(jax.vmap(jax.random.split))(keys), 2, 0)
  pop = jax.vmap(jax.vmap(lambda k: ga.init_population(k, gcfg)))(k_pop)
  if seed_genome is not None:
    pop = pop.at[:, :, 0].set(seed_genome)
  return pop, k_next


def score(kind: str, traj: ro.Trajectory, baseline: Optional[jax.Array]) -> jax.Array:
  """Fitness (S, ...) of trajectories (S, ...); baseline (S, samples, 2) for recovery."""
  if baseline is None:
    return fit.fitness(kind, traj)
  return jax.vmap(functools.partial(fit.fitness, kind))(traj, baseline)



def resolve_backend(name: str) -> str:
  """"mjx" or "mujoco" for ``name``; "auto" is MJX on an accelerator, C MuJoCo on a CPU.

  On a 2-core CPU the C MuJoCo pool runs about 16x more env-steps per second than MJX
  (benchmarks/RESULTS.md), so without an accelerator "auto" picks it, unless the run
  spans several processes (jax.distributed), which only the MJX programs do.
  """
  if name not in BACKENDS:
    raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")
  if name != "auto":
    return name
  return "mjx" if jax.default_backend() != "cpu" or jax.process_count() > 1 else "mujoco"


class _Programs:
  """What both evaluators share: the robot, settings, compile bookkeeping."""

  backend = ""

  def __init__(self, robot: Robot, cfg: Config, kind: str):
    if kind not in fit.KINDS:
      raise ValueError(f"unknown fitness {kind!r}")
    self.robot, self.cfg, self.kind = robot, cfg, kind
    self.timestep = robot.timestep
    cfg.episode.control_steps(self.timestep)  # validates the episode early
    self.layout = ro.Layout.of(robot)
    self._executables = {}
    self.compile_s = 0.0  # total seconds spent compiling, over this evaluator's life

  def compiled(self, fn, *args, **static):
    """The ahead-of-time compiled executable of jitted ``fn`` for these argument shapes.

    Compiled once per shape signature and kept, so repeated experiments of one shape
    (and a resumed run) reuse it; :attr:`compile_s` accumulates the compile time.
    """
    leaves, tree = jax.tree.flatten(args)
    key = (fn, tuple(sorted(static.items())), tree,
           tuple((tuple(x.shape), str(x.dtype)) for x in leaves))
    if key not in self._executables:
      t = time.perf_counter()
      self._executables[key] = self._compile(fn, args, static)
      self.compile_s += time.perf_counter() - t
    return self._executables[key]

  def _compile(self, fn, args, static):
    return fn.lower(*args, **static).compile()

  @property
  def physics_steps(self) -> int:
    """Physics steps per episode."""
    return self.cfg.episode.physics_steps(self.timestep)

  replicated = None  # the sharding of inputs every device sees in full (None: one device)

  def place(self, tree):
    """``tree``'s arrays on this evaluator's devices (replicated over a mesh).

    Goes through host memory, which is what a multi-process mesh accepts (every process
    holds the same values); PRNG keys travel as their key data.
    """
    if self.replicated is None:
      return tree

    def put(x):
      if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return x  # already a global array of this mesh
      if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return jax.random.wrap_key_data(put(jax.random.key_data(x)))
      host = np.asarray(x)
      # Built from this process's copy, with no cross-process check (device_put's
      # check is a collective per leaf, which several processes can call out of step).
      return jax.make_array_from_callback(host.shape, self.replicated, lambda index: host[index])

    return jax.tree.map(put, tree)

  def close(self):
    pass

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


class Evaluator(_Programs):
  """The compiled MJX programs of one (robot, controller, episode, fitness) combination.

  A generation (ask, every rollout, tell) of every scenario and run is one program; a
  chunk of generations is that program under ``lax.scan``. With several devices the
  rollout batch is sharded over them (a 1-D ``Mesh``, axis "batch"; padded to a
  multiple of the device count). The physics agrees with one device to float
  rounding; it is not bit-identical (XLA:CPU compiles per batch shape, and the gait
  is chaotic: see tests/test_sharding.py).

  Attributes:
    robot, cfg: what it was built from.
    kind: "distance_x" or "recovery".
    mesh: the device mesh, or None on one device.
  """

  backend = "mjx"

  def __init__(self, robot: Robot, cfg: Config, kind: str, devices=None):
    super().__init__(robot, cfg, kind)
    devices = list(jax.devices() if devices is None else devices)
    self.mesh = jax.sharding.Mesh(np.array(devices), ("batch",)) if len(devices) > 1 else None
    if self.mesh is not None:
      self.replicated = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec())
    # This process's device: MJX's default, jax.devices()[0], is another process's under
    # jax.distributed.
    self.model = mjx.put_model(robot.mj_model, device=jax.local_devices()[0])
    # Between programs the GA state is replicated; only the rollouts inside are sharded.
    out = {} if self.mesh is None else {"out_shardings": self.replicated}
    self._evolve = jax.jit(self._evolve_chunk, static_argnames=("length",), donate_argnums=(0,), **out)
    self._init = jax.jit(self._init_states, **out)
    simulate = functools.partial(self._rollouts, record_touch=True)
    self._simulate = jax.jit(simulate, **out)
    # What a stored program (mjx_recover.programs) is traced from: name, function, donated args.
    self._stored = {self._evolve: ("evolve_chunk", self._evolve_chunk, (0,)),
                    self._init: ("init_states", self._init_states, ()),
                    self._simulate: ("simulate", simulate, ())}
    self._identity = None

  def _compile(self, fn, args, static):
    """From the program store when it is on and the program runs on one device."""
    if fn in self._stored and self.mesh is None and jax.process_count() == 1:
      name, raw, donate = self._stored[fn]
      if self._identity is None:
        description = description_for(self.robot.xml_path).read_bytes()
        self._identity = programs.identity(self.robot.mj_model, description, self.cfg.to_dict(), self.kind)
      exe = programs.compile_cached(name, raw, args, static, donate, self._identity)
      if exe is not None:
        return exe
    return super()._compile(fn, args, static)

  def _rollouts(self, scenarios: dmg.Scenario, genomes: jax.Array, record_touch: bool = False
                ) -> ro.Trajectory:
    """Trajectories of genomes (S, ..., G) on scenarios (S leading): (S, ...) batched."""
    run = functools.partial(ro.rollout, layout=self.layout, controller=self.cfg.controller,
                            episode=self.cfg.episode, timestep=self.timestep,
                            record_touch=record_touch, unroll=self.cfg.unroll)
    s, batch, g = genomes.shape[0], genomes.shape[1:-1], genomes.shape[-1]
    flat = genomes.reshape(s, -1, g)
    n = flat.shape[1]
    if self.mesh is not None:
      pad = -n % self.mesh.size
      flat = jnp.concatenate([flat, jnp.broadcast_to(flat[:, :1], (s, pad, g))], axis=1)
      flat = jax.lax.with_sharding_constraint(
          flat, jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec(None, "batch")))

    def one_scenario(sc: dmg.Scenario, x: jax.Array) -> ro.Trajectory:
      m = dmg.apply(self.model, sc.fields)
      return jax.vmap(lambda genome: run(m, sc.data0, genome, touch_mask=sc.touch_mask))(x)

    traj = jax.vmap(one_scenario)(scenarios, flat)
    return jax.tree.map(lambda a: a[:, :n].reshape((s,) + batch + a.shape[2:]), traj)

  def _fitness(self, scenarios: dmg.Scenario, baseline: Optional[jax.Array], genomes: jax.Array
               ) -> jax.Array:
    return score(self.kind, self._rollouts(scenarios, genomes), baseline)

  def _init_states(self, keys: jax.Array, scenarios: dmg.Scenario, baseline: Optional[jax.Array],
                   seed_genome: Optional[jax.Array]) -> tuple[ga.GAState, jax.Array]:
    """Random initial populations (S, R, P, G), evaluated; optional seed in slot 0."""
    pop, k_next = initial_populations(keys, self.cfg.ga, seed_genome)
    f = ga.sanitize(self._fitness(scenarios, baseline, pop))
    return ga.GAState(population=pop, fitness=f, key=k_next), f

  def _evolve_chunk(self, states: ga.GAState, scenarios: dmg.Scenario, baseline, params: ga.GAParams,
                    length: int) -> tuple[ga.GAState, Stats]:
    def generation(states, _):
      offspring, states = ask_all(states, params, self.cfg.ga)
      return tell_all(states, offspring, self._fitness(scenarios, baseline, offspring))

    return jax.lax.scan(generation, states, None, length=length)

  def prepare(self, keys, scenarios, baseline, seed_genome, params, length: int, initial: bool = True):
    """Compiles the programs :meth:`start` and :meth:`advance` will run."""
    abstract = jax.eval_shape(self._init, keys, scenarios, baseline, seed_genome)[0]
    if self.mesh is not None:
      abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=self.replicated),
                              abstract)
    if initial:
      self.compiled(self._init, keys, scenarios, baseline, seed_genome)
    self.compiled(self._evolve, abstract, scenarios, baseline, params, length=length)

  def start(self, keys, scenarios, baseline, seed_genome) -> tuple[ga.GAState, jax.Array]:
    return self.compiled(self._init, keys, scenarios, baseline, seed_genome)(
        keys, scenarios, baseline, seed_genome)

  def advance(self, states, scenarios, baseline, params, length: int) -> tuple[ga.GAState, Stats]:
    exe = self.compiled(self._evolve, states, scenarios, baseline, params, length=length)
    states, stats = exe(states, scenarios, baseline, params)
    return states, jax.tree.map(np.asarray, stats)

  def simulate(self, scenarios: dmg.Scenario, genomes) -> ro.Trajectory:
    """Trajectories with touch recorded, as numpy arrays; genomes (S, ..., G)."""
    scenarios, genomes = self.place((scenarios, jnp.asarray(genomes, jnp.float32)))
    traj = self.compiled(self._simulate, scenarios, genomes)(scenarios, genomes)
    return jax.tree.map(np.asarray, traj)


class PoolEvaluator(_Programs):
  """The same experiment with C MuJoCo rollouts over a process pool; the GA stays in JAX.

  Initial populations, offspring and selection are the same jitted functions as the
  MJX evaluator's (same keys, same genomes); only the rollouts run in C MuJoCo
  (:class:`mujoco_backend.Pool`), one generation at a time.
  """

  backend = "mujoco"

  def __init__(self, robot: Robot, cfg: Config, kind: str, processes: Optional[int] = None):
    super().__init__(robot, cfg, kind)
    from mjx_recover import mujoco_backend as mb
    self.pool = mb.Pool(robot.xml_path, cfg.controller, cfg.episode, processes)
    gcfg = cfg.ga
    self._initial = jax.jit(lambda keys, seed: initial_populations(keys, gcfg, seed))
    self._ask = jax.jit(lambda states, params: ask_all(states, params, gcfg))
    self._tell = jax.jit(tell_all)
    self._score = jax.jit(functools.partial(score, kind))

  def _fitness(self, scenarios, baseline, genomes) -> jax.Array:
    traj = self.pool.rollouts(scenarios, np.asarray(genomes))
    return self._score(traj, baseline)

  def prepare(self, keys, scenarios, baseline, seed_genome, params, length: int, initial: bool = True):
    """Compiles the GA's programs (the rollouts need none)."""
    pop, k_next = jax.eval_shape(self._initial, keys, seed_genome)
    states = ga.GAState(pop, jax.ShapeDtypeStruct(pop.shape[:-1], jnp.float32), k_next)
    offspring, reduced = jax.eval_shape(self._ask, states, params)
    if initial:
      self.compiled(self._initial, keys, seed_genome)
    self.compiled(self._ask, states, params)
    self.compiled(self._tell, reduced, offspring, jax.ShapeDtypeStruct(offspring.shape[:-1], jnp.float32))

  def start(self, keys, scenarios, baseline, seed_genome) -> tuple[ga.GAState, jax.Array]:
    pop, k_next = self.compiled(self._initial, keys, seed_genome)(keys, seed_genome)
    f = ga.sanitize(self._fitness(scenarios, baseline, pop))
    return ga.GAState(population=pop, fitness=f, key=k_next), f

  def advance(self, states, scenarios, baseline, params, length: int) -> tuple[ga.GAState, Stats]:
    history = []
    for _ in range(length):
      offspring, states = self.compiled(self._ask, states, params)(states, params)
      f = jnp.asarray(self._fitness(scenarios, baseline, offspring), jnp.float32)
      states, stats = self.compiled(self._tell, states, offspring, f)(states, offspring, f)
      history.append(jax.tree.map(np.asarray, stats))
    return states, Stats(*(np.stack(x) for x in zip(*history)))

  def simulate(self, scenarios: dmg.Scenario, genomes) -> ro.Trajectory:
    traj = self.pool.rollouts(scenarios, np.asarray(genomes, np.float32), record_touch=True)
    return traj._replace(xy=traj.xy.astype(np.float32), start_xy=traj.start_xy.astype(np.float32),
                         min_height=traj.min_height.astype(np.float32))

  def close(self):
    self.pool.close()


def make_evaluator(robot: Robot, cfg: Config, kind: str):
  """The evaluator of ``cfg.backend`` (resolved: see :func:`resolve_backend`)."""
  if resolve_backend(cfg.backend) == "mujoco":
    return PoolEvaluator(robot, cfg, kind, processes=cfg.processes or None)
  return Evaluator(robot, cfg, kind)


def run_keys(seed: int, scenarios: int, runs: int, stream: int) -> jax.Array:
  """(S, R) independent keys: run r of scenario s of stream ``stream`` (0 intact, 1 recovery)."""
  base = jax.random.fold_in(jax.random.key(seed), stream)
  return jax.vmap(lambda s: jax.vmap(lambda r: jax.random.fold_in(jax.random.fold_in(base, s), r))(
      jnp.arange(runs)))(jnp.arange(scenarios))


def chunk_length(generations: int, chunk: int) -> int:
  """The largest divisor of ``generations`` not above ``chunk``: one compiled chunk shape."""
  return max(d for d in range(1, min(chunk, generations) + 1) if generations % d == 0)


class Progress(NamedTuple):
  generation: int
  generations: int
  best: float
  mean: float
  steps_per_s: float
  diverged: int


class Interrupted(Exception):
  """The run was asked to stop (SIGINT/SIGTERM); a checkpoint of ``generation`` was written."""

  def __init__(self, generation: int, generations: int):
    super().__init__(f"stopped after generation {generation} of {generations}")
    self.generation, self.generations = generation, generations


class EvolveResult(NamedTuple):
  """Host-side (numpy) result of :func:`evolve`; axes (S, R, ...)."""

  states: ga.GAState  # device arrays (the key cannot be a numpy array)
  initial_fitness: np.ndarray  # (S, R, P)
  history: Stats  # each (generations, S, R)
  compile_s: float
  run_s: float
  env_steps: int
  resumed_from: int = 0  # generation restored from a checkpoint (0: none)


def _snapshot(generation, states, f0, history, env_steps, baseline, generations):
  """A checkpoint of the loop's state; the history is padded to ``generations`` rows."""
  from mjx_recover.checkpoint import Snapshot
  hist = []
  for k in Stats._fields:
    h = np.concatenate([getattr(x, k) for x in history])
    hist.append(np.concatenate([h, np.zeros((generations - len(h),) + h.shape[1:], h.dtype)]))
  return Snapshot(generation=generation, population=states.population, fitness=states.fitness,
                  key_data=jax.random.key_data(states.key), initial_fitness=f0,
                  best=hist[0], mean=hist[1], diverged=hist[2], env_steps=env_steps, baseline=baseline)


def _snapshot_like(cfg: Config, keys: jax.Array, baseline) -> "checkpoint.Snapshot":
  """The shapes and dtypes of a checkpoint of this evolution."""
  from mjx_recover.checkpoint import Snapshot
  s, r = keys.shape
  p, g, n = cfg.population, cfg.ga.genome_size, cfg.generations
  sds = jax.ShapeDtypeStruct
  return Snapshot(generation=0, population=sds((s, r, p, g), jnp.float32), fitness=sds((s, r, p), jnp.float32),
                  key_data=jax.eval_shape(jax.random.key_data, keys),
                  initial_fitness=sds((s, r, p), jnp.float32), best=sds((n, s, r), jnp.float32),
                  mean=sds((n, s, r), jnp.float32), diverged=sds((n, s, r), jnp.int32), env_steps=0,
                  baseline=None if baseline is None else sds(baseline.shape, jnp.float32))


def evolve(ev, scenarios: dmg.Scenario, keys: jax.Array, baseline=None, seed_genome=None,
           progress: Optional[Callable[[Progress], None]] = None, checkpoints=None,
           should_stop: Optional[Callable[[], bool]] = None, params: Optional[ga.GAParams] = None
           ) -> EvolveResult:
  """Evolves every (scenario, run) for ``cfg.generations``; host-side driver.

  Impure: it times, calls ``progress`` after every chunk, and blocks on the device.

  Args:
    ev: the evaluator (:class:`Evaluator` or :class:`PoolEvaluator`); its fitness kind
      decides what is maximised.
    scenarios: stacked scenarios, leading axis S.
    keys: (S, R) PRNG keys, one per run.
    baseline: (S, samples, 2) baseline per scenario, for recovery fitness.
    seed_genome: (G,) genome placed in every initial population (recovery_init "intact").
    progress: called with a :class:`Progress` after each chunk.
    checkpoints: a :class:`mjx_recover.checkpoint.Checkpoints`; the run continues from
      its latest readable step, and saves after the initial evaluation, every
      ``checkpoints.every`` generations (at chunk ends) and at the end.
    should_stop: polled after every chunk; when true, a checkpoint is written and
      :class:`Interrupted` raised.
    params: GA rates instead of the config's (traced: no recompilation).
  """
  cfg = ev.cfg
  sc = ev.place(jax.tree.map(jnp.asarray, scenarios))
  base = None if baseline is None else ev.place(jnp.asarray(baseline, jnp.float32))
  seed = None if seed_genome is None else ev.place(jnp.asarray(seed_genome))
  params = ev.place(jax.tree.map(jnp.float32, params or cfg.ga_params))
  keys = ev.place(keys)
  length = chunk_length(cfg.generations, cfg.chunk)
  s, r = keys.shape
  per_gen_steps = s * r * cfg.ga.offspring * ev.physics_steps

  restored = None
  if checkpoints is not None:
    like = _snapshot_like(cfg, keys, base)
    restored = checkpoints.latest(like, sharding=ev.replicated)
    if restored is not None and restored.generation % length:
      raise ValueError(f"checkpoint at generation {restored.generation} does not fall on a chunk "
                       f"boundary of {length}; resume with the chunk it was written with")
  compile_before = ev.compile_s
  done = 0 if restored is None else restored.generation
  if done < cfg.generations:
    ev.prepare(keys, sc, base, seed, params, length, initial=restored is None)
  compile_s = ev.compile_s - compile_before
  t_run = time.perf_counter()
  if restored is None:
    states, f0 = ev.start(keys, sc, base, seed)
    f0 = np.asarray(f0)
    history = [Stats(np.zeros((0, s, r), np.float32), np.zeros((0, s, r), np.float32),
                     np.zeros((0, s, r), np.int32))]
    env_steps = s * r * cfg.population * ev.physics_steps
  else:
    states = ev.place(ga.GAState(population=jnp.asarray(restored.population),
                                 fitness=jnp.asarray(restored.fitness),
                                 key=jax.random.wrap_key_data(jnp.asarray(restored.key_data))))
    f0 = np.asarray(restored.initial_fitness)
    history = [Stats(*(np.asarray(getattr(restored, k))[:done] for k in Stats._fields))]
    env_steps = restored.env_steps
    if base is not None and not np.array_equal(np.asarray(restored.baseline), np.asarray(base)):
      from mjx_recover.checkpoint import CheckpointError
      raise CheckpointError(f"the checkpoint in {checkpoints.path} was evolved against another intact "
                            "baseline trajectory than this run's")

  def save():
    checkpoints.save(_snapshot(done, states, f0, history, env_steps, base, cfg.generations))

  if checkpoints is not None and restored is None:
    save()
  saved_at = done
  while done < cfg.generations:
    if should_stop is not None and should_stop():
      if checkpoints is not None and saved_at != done:
        save()
      raise Interrupted(done if checkpoints is not None else 0, cfg.generations)
    t = time.perf_counter()
    states, stats = ev.advance(states, sc, base, params, length)
    history.append(stats)
    done += length
    env_steps += per_gen_steps * length
    if checkpoints is not None and (done - saved_at >= checkpoints.every or done == cfg.generations):
      save()
      saved_at = done
    if progress is not None:
      dt = time.perf_counter() - t
      progress(Progress(generation=done, generations=cfg.generations,
                        best=float(np.max(stats.best[-1])), mean=float(np.mean(stats.mean[-1])),
                        steps_per_s=per_gen_steps * length / dt, diverged=int(stats.diverged.sum())))
  run_s = time.perf_counter() - t_run
  hist = Stats(*(np.concatenate([getattr(h, name) for h in history]) for name in Stats._fields))
  return EvolveResult(states=states, initial_fitness=f0, history=hist, compile_s=compile_s,
                      run_s=run_s, env_steps=env_steps, resumed_from=0 if restored is None else restored.generation)


def best_of(states: ga.GAState) -> tuple[np.ndarray, np.ndarray]:
  """Best genome (S, R, G) and fitness (S, R) of every run."""
  population, fitness = np.asarray(states.population), np.asarray(states.fitness)
  i = np.argmax(fitness, axis=-1)
  genomes = np.take_along_axis(population, i[..., None, None], axis=-2)[..., 0, :]
  return genomes, np.take_along_axis(fitness, i[..., None], axis=-1)[..., 0]


class IntactResult(NamedTuple):
  genome: np.ndarray  # (G,) best controller
  distance_x: float
  initial_best_distance_x: float
  trajectory: ro.Trajectory  # of the best genome, touch recorded, host arrays
  baseline_xy: np.ndarray  # (samples, 2) relative to the start: the "intention"
  run_distances: np.ndarray  # (R,) best distance of every run
  evolve: EvolveResult
  compile_s: float  # all compilation of this experiment, the final re-simulation's included


def evolve_intact(robot: Robot, cfg: Config, progress=None, checkpoints=None, should_stop=None,
                  evaluator=None) -> IntactResult:
  """Evolves the intact gait (fitness: distance along +X) over ``cfg.runs`` runs.

  ``checkpoints`` and ``should_stop`` are passed to :func:`evolve`; ``evaluator``
  defaults to :func:`make_evaluator`'s (closed here if made here).
  """
  ev = evaluator or make_evaluator(robot, cfg, "distance_x")
  try:
    sc = dmg.stack([dmg.scenario(robot, dmg.INTACT)])
    res = evolve(ev, sc, run_keys(cfg.seed, 1, cfg.runs, stream=0), progress=progress,
                 checkpoints=checkpoints, should_stop=should_stop)
    genomes, fitness = best_of(res.states)
    r = int(np.argmax(fitness[0]))
    genome = genomes[0, r]
    traj = jax.tree.map(lambda a: a[0], ev.simulate(sc, genome[None]))
  finally:
    if evaluator is None:
      ev.close()
  return IntactResult(
      genome=genome,
      distance_x=float(fitness[0, r]),
      initial_best_distance_x=float(np.max(res.initial_fitness[0, r])),
      trajectory=traj,
      baseline_xy=traj.relative_xy,
      run_distances=fitness[0],
      evolve=res,
      compile_s=ev.compile_s,
  )


# The paper's Table 2: joint -> (average distance, its std, performance recovery ratio).
PAPER_TABLE2 = {
    1: (29.388, 3.272, 0.692), 2: (30.722, 5.425, 0.723), 3: (26.182, 2.088, 0.616),
    4: (23.477, 4.133, 0.552), 5: (17.724, 2.086, 0.417), 6: (23.805, 4.388, 0.560),
    7: (24.475, 2.929, 0.576), 8: (17.375, 4.220, 0.409),
}
PAPER_INTACT_DISTANCE = 42.441


class Intact(NamedTuple):
  """What recovery needs of the intact gait: its controller and its baseline."""

  genome: np.ndarray  # (G,)
  baseline_xy: np.ndarray  # (samples, 2), relative to the start
  distance_x: float
  touch: Optional[np.ndarray] = None  # (control_steps, feet) of the intact gait, for gait diagrams


class RecoveryResult(NamedTuple):
  """Recovery of S damage scenarios x R runs; host arrays.

  Attributes:
    damages: the S scenarios.
    genomes: (S, R, G) best recovered controller of every run.
    error: (S, R) its re-simulated trajectory's error to the baseline (m; the paper's
      fitness); the GA's own value is ``-evolve.history.best[-1]``.
    recovered: trajectories of those controllers on their damaged bodies, (S, R, ...).
    unadapted: the intact controller on each damaged body, (S, ...).
    evolve: the GA's result (history best is -error).
    compile_s: all compilation of this experiment.
  """

  damages: list
  genomes: np.ndarray
  error: np.ndarray
  recovered: ro.Trajectory
  unadapted: ro.Trajectory
  evolve: EvolveResult
  compile_s: float

  @property
  def distance_x(self) -> np.ndarray:
    """(S, R) distance along +X of each recovered controller on its damaged body."""
    return self.recovered.displacement[..., 0]

  @property
  def unadapted_distance_x(self) -> np.ndarray:
    """(S,) distance along +X of the intact controller on each damaged body."""
    return self.unadapted.displacement[..., 0]


def recover(robot: Robot, cfg: Config, intact: Intact, damages: list, progress=None,
            evaluator=None, unadapted: Optional[ro.Trajectory] = None, checkpoints=None,
            should_stop=None) -> RecoveryResult:
  """Evolves ``cfg.recovery_runs`` recoveries for each damage, all in one program.

  Fitness: minus the paper's summed 100-point distance to the intact baseline.

  Args:
    evaluator: a "recovery" evaluator to reuse (default: :func:`make_evaluator`'s,
      closed here).
    unadapted: the intact controller's trajectories on these damages, if already
      simulated (detection does); simulated here otherwise.
    checkpoints, should_stop: passed to :func:`evolve`.
  """
  ev = evaluator or make_evaluator(robot, cfg, "recovery")
  compile_before = ev.compile_s
  try:
    sc = dmg.stack([dmg.scenario(robot, d) for d in damages])
    s = len(damages)
    baseline = np.broadcast_to(intact.baseline_xy, (s,) + intact.baseline_xy.shape)
    seed = intact.genome if cfg.recovery_init == "intact" else None
    res = evolve(ev, sc, run_keys(cfg.seed, s, cfg.recovery_runs, stream=1), baseline=baseline,
                 seed_genome=seed, progress=progress, checkpoints=checkpoints, should_stop=should_stop)
    genomes, fitness = best_of(res.states)
    recovered = ev.simulate(sc, genomes)
    if unadapted is None:
      unadapted = jax.tree.map(lambda a: a[:, 0], ev.simulate(sc, np.broadcast_to(
          intact.genome, (s, 1) + intact.genome.shape)))
  finally:
    if evaluator is None:
      ev.close()
  # The error of the re-simulated trajectories, so that the error and the distance of a
  # Table 2 row describe one simulation (MJX re-simulating at another batch shape can
  # differ from the GA's own evaluation by a few per cent: chaotic gait, XLA:CPU code
  # that depends on the batch shape; equal on the C backend).
  error = np.asarray(fit.trajectory_error(recovered, jnp.asarray(intact.baseline_xy)))
  return RecoveryResult(damages=list(damages), genomes=genomes, error=error, recovered=recovered,
                        unadapted=unadapted, evolve=res, compile_s=ev.compile_s - compile_before)


def amputations(robot: Robot) -> list:
  """The paper's eight scenarios: joint k broken, the body below it lost."""
  return [dmg.Damage((dmg.Fault("lost", j.number),)) for j in robot.spec.joints]


def table2_rows(robot: Robot, rec: RecoveryResult, intact: Intact) -> list[dict]:
  """One row per scenario, computed from the re-simulated recovered controllers."""
  rows = []
  for i, damage in enumerate(rec.damages):
    joint = robot.spec.joints[damage.faults[0].joint - 1] if len(damage.faults) == 1 else None
    paper = PAPER_TABLE2.get(joint.number) if joint and damage.faults[0].kind == "lost" else None
    d = rec.distance_x[i]
    rows.append({
        "joint": joint.number if joint else None,
        "name": joint.name if joint else damage.name,
        "segment": joint.segment if joint else None,
        "damage": damage.name,
        "unadapted_distance_x": float(rec.unadapted_distance_x[i]),
        "mean_distance_x": float(np.mean(d)),
        "std_distance_x": float(np.std(d)),
        "recovery_ratio": float(np.mean(d) / intact.distance_x),
        "run_distances_x": d.tolist(),
        "mean_trajectory_error": float(np.mean(rec.error[i])),
        "paper_mean_distance": paper[0] if paper else None,
        "paper_std_distance": paper[1] if paper else None,
        "paper_recovery_ratio": paper[2] if paper else None,
    })
  return rows


class DetectionResult(NamedTuple):
  calibration: "object"  # detection.Calibration
  scenarios: list[dict]  # one verdict per damage
  trajectories: ro.Trajectory  # intact controller on each damage, (S, ...)


def detect(robot: Robot, cfg: Config, intact: Intact, damages: list, det=None,
           evaluator=None, genomes: Optional[np.ndarray] = None
           ) -> DetectionResult:
  """Scores a controller on each damaged body against the calibrated threshold.

  One batched simulation covers the damaged bodies and the perturbed intact starts.

  Args:
    genomes: (S, G) controller per damage; default the intact controller everywhere
      (detection before recovery). Calibration always uses the intact controller.
  """
  from mjx_recover import detection
  det = det or detection.DetectionConfig()
  ev = evaluator or make_evaluator(robot, cfg, "recovery")
  pert = detection.intact_perturbations(robot, det)
  sc = dmg.stack([dmg.scenario(robot, d) for d in damages] + pert)
  g = np.broadcast_to(intact.genome, (len(damages) + len(pert), 1, intact.genome.size)).copy()
  if genomes is not None:
    g[:len(damages), 0] = genomes
  try:
    traj = jax.tree.map(lambda a: a[:, 0], ev.simulate(sc, g))
  finally:
    if evaluator is None:
      ev.close()
  scores = np.asarray(fit.trajectory_error(traj, jnp.asarray(intact.baseline_xy)))
  scores = np.where(np.isfinite(scores), scores, np.inf)
  cal = detection.calibrate(scores[len(damages):], det)
  verdicts = [detection.verdict(scores[i], cal, d.name) for i, d in enumerate(damages)]
  return DetectionResult(calibration=cal, scenarios=verdicts,
                         trajectories=jax.tree.map(lambda a: a[:len(damages)], traj))
