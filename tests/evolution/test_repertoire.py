"""The behaviour repertoire: grid archive, duty factors, and recovery from it through the CLI."""

import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_ARGS, c_distance

from mjx_recover import cli
from mjx_recover.evolution import ga
from mjx_recover.evolution import repertoire as rp


def test_archive_keeps_the_best_genome_per_cell():
  archive = rp.empty(25, 3, 2)
  genomes = np.arange(12, dtype=np.float32).reshape(4, 3)
  desc = np.array([[0.1, 0.1], [0.15, 0.1], [0.9, 0.9], [0.5, 0.5]])
  archive = rp.insert(archive, genomes, np.array([1.0, 2.0, 0.5, np.nan]), desc, bins=5)
  cells = np.asarray(rp.cell_index(jnp.asarray(desc), 5))
  assert cells[0] == cells[1] == 0 and cells[2] == 24
  # Of two candidates for one cell the better enters; a non-finite one never does.
  assert int(np.isfinite(archive.fitness).sum()) == 2
  np.testing.assert_array_equal(archive.genomes[0], genomes[1])
  assert archive.fitness[0] == 2.0 and archive.fitness[24] == 0.5
  assert not np.isfinite(archive.fitness[cells[3]])
  # A worse insertion does not replace the elite; a better one does; a new cell is filled.
  worse = rp.insert(archive, -np.ones((1, 3)), np.array([1.5]), desc[:1], bins=5)
  np.testing.assert_array_equal(worse.genomes[0], genomes[1])
  better = rp.insert(archive, -np.ones((2, 3)), np.array([3.0, 0.1]), np.array([[0.1, 0.1], [0.1, 0.9]]), bins=5)
  np.testing.assert_array_equal(better.genomes[0], -np.ones(3))
  assert better.fitness[0] == 3.0
  assert int(np.isfinite(better.fitness).sum()) == 3
  np.testing.assert_allclose(better.descriptors[int(rp.cell_index(jnp.array([0.1, 0.9]), 5))], [0.1, 0.9])


def test_the_archive_programs_compile_cheaper_to_the_same_bits():
  """MAP-Elites' insertion and mutation, compiled as small programs (ga.small_jit: no LLVM
  optimisation on the CPU), give the bits of the default compilation."""
  genomes = jax.random.uniform(jax.random.key(2), (50, 32), minval=-1, maxval=1)
  fitness, desc = jax.random.normal(jax.random.key(3), (50,)), jax.random.uniform(jax.random.key(4), (50, 2))
  args = (rp.empty(64, 32, 2), genomes, fitness, desc, rp.cell_index(desc, 8))
  small, default = rp._insert(*args), jax.jit(rp._insert.__wrapped__)(*args)
  for a, b in zip(small, default):
    np.testing.assert_array_equal(a, b)
  params, gcfg = ga.GAParams(), ga.GAConfig(population=8, genome_size=32)
  mutants = rp.offspring(jax.random.key(5), small, n=20, params=params, gcfg=gcfg)
  again = jax.jit(rp.offspring.__wrapped__, static_argnames=("n", "gcfg"))(jax.random.key(5), small, n=20,
                                                                          params=params, gcfg=gcfg)
  np.testing.assert_array_equal(mutants, again)


def test_iso_line_children_lie_between_two_elites_of_the_filled_cells():
  """Iso+LineDD: without its isotropic spread a child lies on the line through the two
  elites of an archive of two (never an empty cell's zeros); with it alone, it is one
  elite plus N(0, iso_sigma^2) noise on every gene; children are clipped to the genome range."""
  from mjx_recover.config.parts import RepertoireConfig
  archive = rp.empty(9, 4, 2)
  a, b = np.array([0.5, -0.5, 0.2, 0.0], np.float32), np.array([-0.3, 0.1, 0.2, 0.6], np.float32)
  archive = rp.insert(archive, np.stack([a, b]), np.array([1.0, 2.0]), np.array([[0.1, 0.1], [0.9, 0.9]]), bins=3)
  params, gcfg = ga.GAParams(), ga.GAConfig(population=8, genome_size=4)
  line = rp.offspring(jax.random.key(1), archive, n=400, params=params, gcfg=gcfg,
                      rcfg=RepertoireConfig(variation="iso-line", iso_sigma=0.0, line_sigma=0.1))
  line = np.asarray(line)
  inside = np.all(np.abs(line) < 1, axis=1)  # the clipped ones leave the line
  assert 0.9 < inside.mean()
  t = (line - a) @ (b - a) / ((b - a) @ (b - a))
  np.testing.assert_allclose(line[inside], a + t[inside, None] * (b - a), atol=1e-6)
  assert np.all(line[:, 2] == np.float32(0.2))  # both elites' shared gene: on the line
  # Half the pairs are one elite twice (the child is that elite); the others step
  # N(0, line_sigma^2) times b - a from a, or a - b from b.
  same = np.isclose(t, 0, atol=1e-6) | np.isclose(t, 1, atol=1e-6)
  assert 0.4 < same.mean() < 0.6
  np.testing.assert_allclose(np.std(np.where(t < 0.5, t, 1 - t)[~same]), 0.1, rtol=0.15)
  iso = np.asarray(rp.offspring(jax.random.key(2), archive, n=2000, params=params, gcfg=gcfg,
                                rcfg=RepertoireConfig(variation="iso-line", iso_sigma=0.05, line_sigma=0.0)))
  near_a = np.linalg.norm(iso - a, axis=1) < np.linalg.norm(iso - b, axis=1)
  assert 0.4 < near_a.mean() < 0.6  # parents uniform over the two filled cells
  noise = np.concatenate([iso[near_a] - a, iso[~near_a] - b])
  np.testing.assert_allclose(noise.std(axis=0), 0.05, rtol=0.1)
  assert np.all(noise != 0)  # every gene moves (the GA's mutation moves 5 %)
  wide = rp.offspring(jax.random.key(3), archive, n=200, params=params, gcfg=gcfg,
                      rcfg=RepertoireConfig(variation="iso-line", iso_sigma=2.0, line_sigma=0.0))
  assert np.abs(np.asarray(wide)).max() == 1.0
  # Mixed: the first half mutated as the GA mutates (about 5 % of the genes move), the rest
  # Iso+LineDD (every gene moves).
  mixed = np.asarray(rp.offspring(jax.random.key(4), archive, n=400, params=params, gcfg=gcfg,
                                  rcfg=RepertoireConfig(variation="mixed", iso_sigma=0.05, line_sigma=0.0)))
  moved = np.minimum(np.abs(mixed - a), np.abs(mixed - b)) > 0  # per gene, off the nearer elite
  assert moved[:200].mean() < 0.15 and moved[200:].all()


def test_duty_factors_of_a_hand_made_touch_sequence():
  touch = np.array([[1, 0, 0, 1], [1, 1, 0, 1], [0, 0, 0, 1], [1, 0, 0, 1]], bool)  # 4 steps, 4 feet
  np.testing.assert_allclose(rp.duty_factors(touch), [0.75, 0.25, 0.0, 1.0])
  assert rp.cell_index(rp.duty_factors(touch), 5) == np.ravel_multi_index((3, 1, 0, 4), (5,) * 4)


class ByFirstWeight:
  """An evaluator whose rollout goes genome[0] m along +X and touches with foot k while
  weight k + 1 is positive: the archive's elites can be told from the genomes alone."""

  def simulate(self, scenarios, genomes):
    g = np.asarray(genomes)
    touch = np.repeat((g[..., 1:5] > 0)[..., None, :], 4, axis=-2)  # (N, batch, 4 steps, 4 feet)
    return types.SimpleNamespace(finite=np.ones(g.shape[:-1], bool), touch=touch,
                                 displacement=np.stack([g[..., 0], 0 * g[..., 0], 0 * g[..., 0]], -1))


class FlipsOnWeightFive(ByFirstWeight):
  """ByFirstWeight's rollout as a trajectory of 10 samples, genome[0] m along +X at an even
  pace, turning upside down at the 6th sample (0.6 of the way) while weight 5 is positive."""

  def simulate(self, scenarios, genomes):
    from mjx_recover.sim.rollout import Trajectory
    g, base = np.asarray(genomes), super().simulate(scenarios, genomes)
    x = g[..., :1, None] * np.linspace(0.1, 1.0, 10)[:, None] * np.array([1.0, 0.0])  # (N, batch, 10, 2)
    up = np.where((g[..., 5:6] > 0) & (np.arange(10) >= 5), -1.0, 1.0)
    return Trajectory(xy=x.reshape(g.shape[:-1] + (10, 2)), start_xy=np.zeros(g.shape[:-1] + (2,)), touch=base.touch,
                      min_height=np.zeros(g.shape[:-1]), finite=base.finite, up=up)


class LuckyFromItsOwnStart(ByFirstWeight):
  """ByFirstWeight's rollout, except that a genome whose weight 6 is positive goes 2 m from
  each body's own start (scenario s * 3, of 3 starts a body) and 0 m from the others."""

  def simulate(self, scenarios, genomes):
    base, g = super().simulate(scenarios, genomes), np.asarray(genomes)
    own = (np.asarray(scenarios) % 3 == 0)[:, None]
    x = np.where(g[..., 6] > 0, np.where(own, 2.0, 0.0), g[..., 0])
    return types.SimpleNamespace(**{**vars(base), "displacement": np.stack([x, 0 * x, 0 * x], -1)})


def test_the_final_choice_keeps_the_elite_that_goes_far_from_every_start():
  """``reselect``: of each archive's best elites, the one farthest on average over the final
  starts, every body its own; the archive's best when it may look at one elite or one
  start only; an empty cell never, whatever its genome. What it chose from comes back:
  the candidates best first and each one's distance from every start, the own start first."""
  from mjx_recover.evolution.search import reselect
  lucky, steady, empty = np.zeros((3, 32), np.float32)
  lucky[6], lucky[0], steady[0], empty[0] = 1.0, 0.1, 0.8, 9.0  # lucky: 2 m once, 0 m from the other starts
  genomes = np.stack([np.stack([lucky, steady, empty]), np.stack([empty, steady, lucky])])[:, None]  # (S=2, R=1, 3, G)
  fitness = np.array([[[2.0, 0.8, -np.inf]], [[-np.inf, 0.8, 2.0]]], np.float32)  # as the search scored them
  archive = rp.Archive(genomes, fitness, np.zeros((2, 1, 3, 4), np.float32))
  ev = LuckyFromItsOwnStart()
  for count, finals, want in ((3, np.arange(6), steady), (1, np.arange(6), lucky), (3, np.arange(2) * 3, lucky)):
    picked, rollouts, candidates, per_start = reselect(ev, finals, archive, count)
    np.testing.assert_array_equal(picked, np.broadcast_to(want, (2, 1, 32)))
    assert rollouts == len(finals) * count  # every start of both bodies, for each of the elites looked at
    np.testing.assert_array_equal(candidates, np.stack([[lucky, steady, empty][:count]] * 2)[:, None])
    starts = len(finals) // 2
    lucky_x = [2.0] + [0.0] * (starts - 1)  # 2 m from its own start only
    want_x = np.array([lucky_x, [0.8] * starts, [-np.inf] * starts], np.float32)[:count]
    np.testing.assert_allclose(per_start, np.broadcast_to(want_x, (2, 1, count, starts)), rtol=1e-6)


def test_the_final_starts_are_each_bodys_own_and_then_perturbed_ones(robot, tiny_cfg):
  """``final_scenarios``: none while the search keeps the archive's best; otherwise, body
  after body, the body's own start (the search's first) and ``final_starts - 1`` poses
  within ``start_noise_deg`` of it."""
  import dataclasses
  from mjx_recover.config.parts import RepertoireConfig
  from mjx_recover.evolution.starts import final_scenarios, start_scenarios
  from mjx_recover.sim import damage as dmg
  damages = [dmg.parse("1", robot), dmg.parse("5", robot)]
  assert final_scenarios(robot, tiny_cfg, damages) is None
  cfg = dataclasses.replace(tiny_cfg, repertoire=RepertoireConfig(final_elites=4, final_starts=3))
  qpos = np.asarray(final_scenarios(robot, cfg, damages).data0.qpos)  # (2 x 3, nq)
  np.testing.assert_array_equal(qpos[::3], np.asarray(start_scenarios(robot, tiny_cfg, damages).data0.qpos))
  off = np.abs(qpos.reshape(2, 3, -1)[:, 1:] - qpos.reshape(2, 3, -1)[:, :1])
  assert off.max() <= np.radians(cfg.start_noise_deg) + 1e-6 and (off.max(-1) > 1e-4).all()


def test_upright_map_elites_counts_the_distance_until_the_torso_turns_over(robot, tiny_cfg):
  """``upright``: an elite's performance is its distance until its first upside-down
  sample, less 100 m if it turns over; without it, its whole distance."""
  from mjx_recover.config.parts import RepertoireConfig
  rcfg = RepertoireConfig(bins=2, batch=16, iterations=2)
  keys = ga.run_keys(0, 1, 1, stream=2)
  for upright in (False, True):
    built = rp.build_many(robot, tiny_cfg, rcfg, FlipsOnWeightFive(), np.arange(1), keys, upright=upright)
    filled = built.archive.fitness[0, 0] > -np.inf
    g = built.archive.genomes[0, 0][filled]
    flips = g[:, 5] > 0
    want = np.where(flips & upright, 0.6 * g[:, 0] - 100.0, g[:, 0])
    np.testing.assert_allclose(built.archive.fitness[0, 0][filled], want, rtol=1e-6, atol=1e-4)
    assert flips.any() and (~flips).any()


def test_seeds_take_the_first_batch_of_each_bodys_archives(robot, tiny_cfg):
  """MAP-Elites seeded (``seeds``, the repertoire's elites on a damaged body): each body's
  archives start from its own seeds, within the same batch, the rest random."""
  from mjx_recover.config.parts import RepertoireConfig
  rcfg = RepertoireConfig(bins=2, batch=4, iterations=1)
  keys = ga.run_keys(0, 2, 2, stream=2)  # 2 bodies x 2 runs
  seeds = np.zeros((2, 1, 32), np.float32)
  seeds[:, 0, 0] = 5.0, 7.0  # farther than any random genome (weights within [-1, 1])
  built = rp.build_many(robot, tiny_cfg, rcfg, ByFirstWeight(), np.arange(2), keys, seeds=seeds)
  np.testing.assert_array_equal(built.best[..., 0], [[5.0, 5.0], [7.0, 7.0]])  # (S, R) after the first batch
  assert np.all(built.best[..., 1] >= built.best[..., 0])
  unseeded = rp.build_many(robot, tiny_cfg, rcfg, ByFirstWeight(), np.arange(2), keys)
  assert unseeded.best[..., 0].max() <= 1.0
  one = rp.build_many(robot, tiny_cfg, rcfg, ByFirstWeight(), np.arange(2), keys, seeds=seeds[0, 0])  # (G,)
  np.testing.assert_array_equal(one.best[..., 0], 5.0)
  with pytest.raises(ValueError, match="do not fit"):
    rp.build_many(robot, tiny_cfg, rcfg, ByFirstWeight(), np.arange(2), keys, seeds=np.zeros((2, 5, 32)))


def test_repertoire_recovery_through_the_cli(pipeline_run, robot, tmp_path, capsys):
  """Build a tiny repertoire on the intact gait's folder, recover from it, then refine
  with the GA seeded by the best elites: the refined recovery is never worse than the
  elite it started from (the GA keeps its best half); so is MAP-Elites seeded with them
  (its first batch holds the elite, its archive keeps the farthest), and so is the upper
  bound seeded with them."""
  rep = tmp_path / "rep"
  assert cli.main(["--experiment", "repertoire", "--intact", str(pipeline_run), "--out", str(rep), *TINY_ARGS,
                   "--repertoire-batch", "16", "--repertoire-iterations", "1", "--processes", "1"]) == 0
  part = json.loads((rep / "summary.json").read_text())["repertoire"]
  saved = np.load(rep / "repertoire.npz")
  assert part["filled"] == int(np.isfinite(saved["fitness"]).sum()) > 0
  assert part["rollouts"] == 32 and len(part["rows"]) == 8
  assert part["best_distance_x"] == pytest.approx(float(saved["fitness"].max()))
  assert all(r["ga_recovery_ratio"] is not None for r in part["rows"])  # the folder's Table 2
  assert (rep / "repertoire.png").stat().st_size > 0
  refined = tmp_path / "refined"
  assert cli.main(["--experiment", "recover", "--damage", "5", "--intact", str(pipeline_run), "--out", str(refined),
                   *TINY_ARGS, "--generations", "2", "--recovery-init", "repertoire", "--repertoire", str(rep),
                   "--processes", "1"]) == 0
  refined_summary = json.loads((refined / "summary.json").read_text())
  (row,) = refined_summary["table2"]
  assert refined_summary["recovery"]["seed_rollouts_per_damage"] == part["filled"]
  elite = next(r for r in part["rows"] if r["damage"] == "lost:5")
  assert row["mean_trajectory_error"] <= elite["error"] + 1e-3
  capsys.readouterr()
  archive = tmp_path / "archive"
  assert cli.main(["--experiment", "recover", "--damage", "5", "--intact", str(pipeline_run), "--out", str(archive),
                   *TINY_ARGS, "--recovery", "map-elites", "--repertoire-batch", "16", "--repertoire-iterations", "1",
                   "--recovery-init", "repertoire", "--repertoire", str(rep), "--processes", "1"]) == 0
  assert f"recovery seeded with the repertoire's best {min(16, part['filled'])} elites" in capsys.readouterr().out
  (row,) = json.loads((archive / "summary.json").read_text())["table2"]
  assert min(row["run_distances_x"]) >= elite["distance_x"] - 1e-4
  assert (f"evaluations per run), seeded with the best elites of the repertoire in {rep} (all {part['filled']} "
          "tried once on each damaged body first):") in (archive / "table2.md").read_text()
  # The bound seeded by the elites that go farthest on the damaged body: never below the
  # farthest of them (each re-simulated here in C MuJoCo), and its search Iso+LineDD.
  farthest = max(c_distance(robot, "5", g) for g in rp.elites(rp.load(rep / "repertoire.npz")[0]))
  bound = tmp_path / "bound"
  assert cli.main(["--experiment", "upper-bound", "--damage", "5", "--intact", str(pipeline_run), "--out", str(bound),
                   *TINY_ARGS, "--recovery", "map-elites", "--repertoire-batch", "16", "--repertoire-iterations", "1",
                   "--repertoire-variation", "iso-line", "--recovery-init", "repertoire", "--repertoire", str(rep),
                   "--processes", "1"]) == 0
  summary = json.loads((bound / "summary.json").read_text())
  assert summary["upper_bound"][0]["max_distance_x"] >= farthest - 1e-4
  assert summary["upper_bound_timing"]["seed_rollouts_per_damage"] == part["filled"]
  assert "Iso+LineDD 0.02/0.2), 16 genomes x 2 iterations" in (bound / "upper_bound.md").read_text()
  assert f"that go farthest on each body (all {part['filled']} tried once on it first)" in (
      bound / "upper_bound.md").read_text()


def test_repertoire_flags_are_checked(tmp_path, capsys):
  assert cli.main(["--experiment", "table2", "--recovery-init", "repertoire", "--out", str(tmp_path / "a")]) == 2
  assert "--repertoire DIR" in capsys.readouterr().err
  assert cli.main(["--repertoire-bins", "4", "--out", str(tmp_path / "b")]) == 2
  assert "go with --experiment repertoire" in capsys.readouterr().err
  assert cli.main(["--experiment", "upper-bound", "--recovery-init", "intact", "--out", str(tmp_path / "u")]) == 2
  assert "--experiment upper-bound does not take it" in capsys.readouterr().err
  assert cli.main(["--iso-sigma", "0.1", "--experiment", "repertoire", "--out", str(tmp_path / "i")]) == 2
  assert "--iso-sigma and --line-sigma go with --repertoire-variation iso-line or mixed" in capsys.readouterr().err
  assert cli.main(["--experiment", "repertoire", "--final-elites", "4", "--out", str(tmp_path / "f")]) == 2
  assert "--final-elites and --final-starts go with --recovery map-elites" in capsys.readouterr().err
  assert cli.main(["--experiment", "recover", "--damage", "5", "--recovery", "map-elites", "--final-starts", "0",
                   "--out", str(tmp_path / "z")]) == 2
  assert "repertoire final_starts must be a positive integer, got 0" in capsys.readouterr().err
  assert not (tmp_path / "z").exists()
  assert cli.main(["--experiment", "repertoire", "--repertoire-variation", "iso-line", "--line-sigma", "-1",
                   "--out", str(tmp_path / "n")]) == 2
  assert "--line-sigma must be a finite number at least 0, got -1.0" in capsys.readouterr().err
  assert cli.main(["--experiment", "closed-loop", "--damage", "lost:5", "--recovery-init", "repertoire",
                   "--repertoire", str(tmp_path), "--out", str(tmp_path / "l")]) == 2
  assert "goes with pipeline, table2, recover, upper-bound; --experiment closed-loop" in capsys.readouterr().err
  assert cli.main(["--experiment", "recover", "--damage", "5", "--recovery-init", "repertoire",
                   "--repertoire", str(tmp_path), "--out", str(tmp_path / "c")]) == 2
  assert "no readable repertoire" in capsys.readouterr().err
  assert not (tmp_path / "c").exists()


def test_a_stop_request_ends_the_build_before_its_next_iteration(robot, tiny_cfg, tmp_path):
  """A build without checkpoints: a stop ends it before the next batched simulation,
  with the line that says it starts again on --resume."""
  from mjx_recover.evolution.evolve import Interrupted
  from mjx_recover.experiments.context import RunContext

  class NoSimulation:
    def simulate(self, *args):
      raise AssertionError("simulated after the stop")

  ctx = RunContext(tmp_path, stop=lambda: True)
  with pytest.raises(Interrupted, match="during the repertoire build, which starts again on --resume"):
    rp.build(robot, tiny_cfg, tiny_cfg.repertoire, NoSimulation(), check_stop=lambda: ctx.check_stop("the repertoire build", True))


@pytest.mark.parametrize("archives", ["intact", "two on a damaged body"])
def test_a_stopped_build_resumes_from_its_checkpoint_to_the_uninterrupted_archive(robot, tiny_cfg, tmp_path,
                                                                                   archives):
  """Stopped after its third iteration and built again over the same checkpoints, the
  archive, coverage and best are those of a build never stopped: the intact repertoire
  (one archive), and a damaged body's two archives scored from two starts (the
  recovery's and the bound's MAP-Elites)."""
  import dataclasses
  from mjx_recover.config.parts import RepertoireConfig
  from mjx_recover.evolution import evaluators
  from mjx_recover.evolution.evolve import Interrupted
  from mjx_recover.evolution.ga import run_keys
  from mjx_recover.evolution.starts import start_scenarios
  from mjx_recover.experiments.context import RunContext
  from mjx_recover.sim import damage as dmg

  cfg = tiny_cfg.replace(backend="mujoco")
  rcfg = RepertoireConfig(bins=2, batch=8, iterations=4)
  ev = evaluators.PoolEvaluator(robot, cfg, "distance_x", processes=2)  # the session's pool size
  if archives == "intact":
    build = lambda **kw: rp.build(robot, cfg, rcfg, ev, **kw)  # noqa: E731
  else:
    two = cfg.replace(starts=2)
    sc = start_scenarios(robot, two, [dmg.parse("1", robot)])
    build = lambda **kw: rp.build_many(robot, two, rcfg, ev, sc, run_keys(0, 1, 2, stream=2), starts=2, **kw)  # noqa: E731

  def checkpoints(folder):
    return RunContext(folder, checkpoint_every=2).checkpoints("repertoire", cfg, robot, repertoire=dataclasses.asdict(rcfg))

  try:
    whole = build()
    calls = []
    ctx = RunContext(tmp_path, stop=lambda: len(calls) > 3)  # a stop asked for before iteration 3

    def check_stop():
      calls.append(1)
      ctx.check_stop("the repertoire build", True)

    with pytest.raises(Interrupted, match="stopped after iteration 3 of 5"):
      build(checkpoints=checkpoints(tmp_path), check_stop=check_stop)
    assert checkpoints(tmp_path).steps() == [2, 3]  # every 2 iterations, and where it stopped
    resumed = build(checkpoints=checkpoints(tmp_path))
    assert resumed.resumed_from == 3
    for a, b in zip(whole.archive, resumed.archive):
      np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(whole.coverage, resumed.coverage)
    np.testing.assert_array_equal(whole.best, resumed.best)
    assert np.isfinite(whole.archive.fitness).sum() >= 2  # the archive holds elites to compare
    if archives != "intact":  # the two runs' archives, from their own keys
      assert not np.array_equal(whole.archive.genomes[0, 0], whole.archive.genomes[0, 1])
  finally:
    ev.close()
