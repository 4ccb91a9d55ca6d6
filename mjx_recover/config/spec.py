"""What one command asked for, as saved to a results folder's run.json."""

from __future__ import annotations

import dataclasses

from mjx_recover.config import Config

FORMAT = 2  # of run.json; 1: flat, before the config tree (read by RunSpec.from_json)


@dataclasses.dataclass(frozen=True)
class RunSpec:
  """What one command asked for (saved to a results folder's run.json; ``--resume``
  reads it back).

  Attributes:
    experiment: a name of :data:`mjx_recover.experiments.EXPERIMENTS`.
    config: every setting.
    intact: an earlier results folder whose intact gait is reused (None: evolve one).
    damage: the damage text of ``recover``, ``upper-bound`` and ``closed-loop``.
    joints: the joints whose amputations ``pipeline`` and ``table2`` recover, comma
      separated paper numbers or names (None: all 8).
    scenarios: the single faults of ``detect`` (None: every joint lost, limp, locked).
    repertoire: an earlier repertoire folder, for ``recovery_init="repertoire"``.
    seed_runs: earlier results folders, comma separated, whose controllers for each damaged
      body start ``upper-bound``'s search of it (None: none).
    checkpoint_every: generations between checkpoints (None: the default).
    video: also render GIFs and Fig. 8 strips.
  """

  experiment: str = "pipeline"
  config: Config = dataclasses.field(default_factory=Config)
  intact: str | None = None
  damage: str | None = None
  joints: str | None = None
  scenarios: str | None = None
  repertoire: str | None = None
  seed_runs: str | None = None
  checkpoint_every: int | None = None
  video: bool | None = None

  def to_json(self) -> dict:
    return {"format": FORMAT, **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                                 if f.name != "config"}, "config": self.config.to_dict()}

  @classmethod
  def from_json(cls, raw: dict) -> RunSpec:
    """A spec from run.json, of this format or of format 1 (flat: the run-level flags
    beside a flat config); a newer format is refused."""
    raw = dict(raw)
    version = raw.pop("format", 1)
    if version > FORMAT:
      raise ValueError(f"run.json format {version} is newer than this mjx_recover's ({FORMAT}); upgrade it")
    config = raw.pop("config")
    if version == 1:
      return cls._from_format_1(raw, config)
    return cls(config=Config.from_dict(config), **raw)

  @classmethod
  def _from_format_1(cls, raw: dict, config: dict) -> RunSpec:
    run = {k: raw.pop(k, None) for k in ("experiment", "intact", "damage", "scenarios", "repertoire",
                                         "checkpoint_every", "video")}
    cfg = Config.from_dict(config)
    for flag, value in raw.items():
      if flag not in FORMAT_1_PATHS:
        raise ValueError(f"run.json (format 1): unknown setting {flag!r}")
      if value is not None:
        cfg = cfg.with_path(FORMAT_1_PATHS[flag], value)
    # Runs saved before the lock-angle refinement existed ran without it.
    if "lock_refinements" not in raw and run["experiment"] in ("detect", "closed-loop", "closed-loop-table"):
      cfg = cfg.with_path("faults.diagnosis.lock_refinements", 0)
    return cls(config=cfg, **run)


# Format 1's run-level flags that are config settings now.
FORMAT_1_PATHS = {
    "fault_time": "faults.fault_time", "intact_episodes": "faults.intact_episodes",
    "diagnosis_window": "faults.diagnosis.window_s", "lock_refinements": "faults.diagnosis.lock_refinements",
    "noise_encoder": "faults.noise.encoder_rad", "noise_position": "faults.noise.position_m",
    "noise_orientation": "faults.noise.orientation_rad", "noise_gyro": "faults.noise.gyro_rad_s",
    "noise_touch": "faults.noise.touch_flip", "repertoire_bins": "repertoire.bins",
    "repertoire_batch": "repertoire.batch", "repertoire_iterations": "repertoire.iterations",
}
