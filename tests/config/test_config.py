"""The config tree: round trip, dotted paths, presets, and run.json of both formats."""

import dataclasses

import pytest

from mjx_recover import paper
from mjx_recover.config import CLOSED_LOOP_LOCK_NOISE_DEG, CLOSED_LOOP_STARTS, Config
from mjx_recover.config.spec import FORMAT, RunSpec


def test_the_defaults_are_the_papers():
  cfg = Config()
  assert (cfg.population, cfg.generations, cfg.recovery_runs) == (paper.POPULATION, paper.GENERATIONS, paper.RUNS)
  assert (cfg.crossover_rate, cfg.mutation_rate) == (paper.CROSSOVER_RATE, paper.MUTATION_RATE)
  assert (cfg.ga.population, cfg.ga_params.crossover_rate) == (paper.POPULATION, paper.CROSSOVER_RATE)


def test_the_tree_round_trips_through_dicts_and_dotted_paths():
  cfg = Config().with_path("faults.noise.encoder_rad", 0.01).with_path("repertoire.bins", 3).with_path("seed", 7)
  assert (cfg.faults.noise.encoder_rad, cfg.repertoire.bins, cfg.seed) == (0.01, 3, 7)
  assert cfg.at_path("faults.noise.encoder_rad") == 0.01
  assert Config.from_dict(cfg.to_dict()) == cfg
  assert Config().faults.noise.encoder_rad != 0.01  # the copy changed, not the default
  with pytest.raises(ValueError, match=r"unknown config.faults keys: \['bogus'\]"):
    Config.from_dict({**cfg.to_dict(), "faults": {"bogus": 1}})


def test_a_checkpoint_sees_only_the_evolution_settings():
  """Detection and repertoire settings do not make an evolution's checkpoint foreign."""
  a, b = Config(), Config().with_path("faults.intact_episodes", 5)
  assert a.evolution_dict() == b.evolution_dict() and a.to_dict() != b.to_dict()
  assert not {"detection", "faults", "repertoire"} & set(a.evolution_dict())


def test_presets_with_flags_on_top():
  quick = Config.preset(quick=True, population=8, **{"repertoire.iterations": 3})
  assert (quick.population, quick.generations) == (8, Config.quick().generations)
  assert (quick.repertoire.batch, quick.repertoire.iterations) == (Config.quick().repertoire.batch, 3)
  assert quick.faults.intact_episodes < Config().faults.intact_episodes
  assert Config.quick().repertoire.batch * Config.quick().repertoire.iterations < (
      Config().repertoire.batch * Config().repertoire.iterations / 50)
  closed = Config.closed_loop()
  assert (closed.starts, closed.resample_starts, closed.lock_noise_deg) == (
      CLOSED_LOOP_STARTS, True, CLOSED_LOOP_LOCK_NOISE_DEG)
  one = Config.closed_loop(starts=1)  # the paper's one start: neither resampling nor lock noise
  assert (one.starts, one.resample_starts, one.lock_noise_deg) == (1, False, 0.0)


def test_run_json_of_this_format_round_trips():
  spec = RunSpec(experiment="detect", config=Config().with_path("faults.fault_time", 0.5), scenarios="lost:5")
  raw = spec.to_json()
  assert raw["format"] == FORMAT and RunSpec.from_json(raw) == spec


def test_run_json_of_format_1_is_read():
  """A run saved before the config tree: run-level flags beside a flat config."""
  flat = {k: v for k, v in Config(population=8).to_dict().items() if k not in ("detection", "faults", "repertoire")}
  old = {"experiment": "detect", "intact": "/some/run", "damage": None, "checkpoint_every": None, "video": None,
         "scenarios": "lost:5", "fault_time": 0.5, "intact_episodes": None, "diagnosis_window": None,
         "lock_refinements": None, "noise_encoder": 0.004, "noise_position": None, "noise_orientation": None,
         "noise_gyro": None, "noise_touch": None, "repertoire": None, "repertoire_bins": None,
         "repertoire_batch": None, "repertoire_iterations": None, "config": flat}
  spec = RunSpec.from_json(old)
  assert (spec.experiment, spec.intact, spec.scenarios) == ("detect", "/some/run", "lost:5")
  assert (spec.config.population, spec.config.faults.fault_time) == (8, 0.5)
  assert spec.config.faults.noise.encoder_rad == 0.004
  assert spec.config.faults.intact_episodes == Config().faults.intact_episodes  # None: the default
  assert spec.config.faults.diagnosis.lock_refinements == Config().faults.diagnosis.lock_refinements
  # Saved before --lock-refinements existed: it ran without the refinement.
  before = RunSpec.from_json({k: v for k, v in old.items() if k != "lock_refinements"})
  assert before.config.faults.diagnosis.lock_refinements == 0
  with pytest.raises(ValueError, match="newer than this"):
    RunSpec.from_json({**spec.to_json(), "format": FORMAT + 1})
  assert dataclasses.is_dataclass(spec)


def test_cmaes_recovery_scores_what_the_ga_scores_and_refuses_resampled_starts():
  """The paper's 50 + 300 x 25 = 7,550 evaluations per run are CMA-ES's 302 x 25; the
  quick preset's 16 + 10 x 8 = 96 are 12 x 8. Resampled starts (the GA's survivors scored
  again) have no CMA-ES meaning and are refused in one line."""
  from mjx_recover.evolution import search
  for cfg, lam, generations in ((Config(recovery_method="cmaes"), 25, 302),
                                (Config.quick(recovery_method="cmaes"), 8, 12)):
    assert (search.cmaes_params(cfg).lam, search.damaged_generations(cfg)) == (lam, generations)
    assert lam * generations == cfg.population + cfg.generations * cfg.ga.offspring == cfg.evaluations_per_run
  assert search.damaged_generations(Config()) == paper.GENERATIONS
  assert "302 generations (the GA's 7,550 evaluations" in search.search_text(Config(recovery_method="cmaes"))
  with pytest.raises(ValueError, match="recovery_method must be one of"):
    Config(recovery_method="pso")


def test_map_elites_scores_its_archives_builds_from_one_start():
  """MAP-Elites on a damaged body scores the repertoire's batch each iteration, the
  random one included (1,024 x 101 by default, 13.7x the GA's 7,550); it scores from fixed
  starts, so resampled starts are refused, and it
  goes only with experiments that search a damaged body."""
  from mjx_recover.evolution import search
  from mjx_recover.experiments import plan
  cfg = Config(recovery_method="map-elites")
  assert (search.search_evaluations(cfg), search.damaged_generations(cfg)) == (1024 * 101, 101)
  assert search.search_evaluations(Config()) == 7550
  assert "1024 genomes x 101 iterations (103,424 evaluations per run)" in search.search_text(cfg)
  with pytest.raises(ValueError, match="from fixed starts"):
    Config(recovery_method="map-elites", starts=2, resample_starts=True)
  with pytest.raises(ValueError, match="goes with the experiments that search a damaged body"):
    plan(RunSpec(experiment="closed-loop-table", config=cfg), None)
  with pytest.raises(ValueError, match="resample_starts is the GA's"):
    Config(recovery_method="cmaes", starts=2, resample_starts=True)
  with pytest.raises(ValueError, match="6 CMA-ES tries of 51 generations leave none of the 302"):
    Config(recovery_method="cmaes", cmaes_restarts=5, cmaes_restart_generations=51)
  assert "the best of 4 tries of 50 generations" in search.search_text(
      Config(recovery_method="cmaes", cmaes_restarts=3))
