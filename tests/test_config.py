"""Settings: one declaration each, command lines generated from the nested configs."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import typing

import pytest

from mcia import cli
from mcia.data.dataset import DatasetConfig
from mcia.diffusion.denoiser import DenoiserConfig
from mcia.diffusion.sampler import SamplerConfig
from mcia.diffusion.train import TrainConfig, train_config_from_meta
from mcia.interaction.env import EnvConfig
from mcia.interaction.guidance import GuidanceConfig
from mcia.interaction.space import SpaceConfig
from mcia.planner.network import PlannerConfig
from mcia.planner.ppo import PPOConfig

LIBRARY = (SamplerConfig, SpaceConfig, GuidanceConfig, EnvConfig, PPOConfig, PlannerConfig, DenoiserConfig,
           DatasetConfig, TrainConfig)
# (module, config class, parse aliases) of every command.
COMMANDS = [
    ("experiments.ppo", "MainConfig", None),
    ("experiments.generate", "GenerateConfig", None),
    ("experiments.evaluate", "EvaluateConfig", None),
    ("experiments.applications", "ApplicationsConfig", None),
    ("experiments.sample_quality", "SampleQualityConfig", {"steps": "ddim-steps"}),
    ("experiments.preview", "PreviewConfig", None),
    ("experiments.ship_model", "ShipConfig", None),
    ("experiments.reference_stats", "ReferenceConfig", None),
    ("benchmarks.env", "BenchConfig", None),
    ("benchmarks.sampler", "BenchConfig", {"steps": "ddim-steps"}),
    ("benchmarks.scaling", "ScalingConfig", None),
]
# Names that every command declares for itself: its own output directory and seed.
PER_COMMAND = {"out", "seed"}


def _command_configs():
    out = [(f"{m}.{c}", getattr(importlib.import_module(m), c), a) for m, c, a in COMMANDS]
    return out + [("train_diffusion", TrainConfig, None), ("prepare_data", DatasetConfig, {"out": "cache"})]


def _parser(cls, aliases=None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    cli.add_dataclass_arguments(parser, cls, aliases)
    return parser


def _declared(cls) -> dict[str, tuple]:
    """``{name: (type, default)}`` of the fields ``cls`` declares itself (nested configs excluded)."""
    hints = typing.get_type_hints(cls)
    default = cls()
    return {f.name: (hints[f.name], getattr(default, f.name)) for f in dataclasses.fields(cls)
            if not dataclasses.is_dataclass(hints[f.name])}


def test_a_setting_is_declared_once():
    """A command's config nests the library's configs; it never re-declares one of their fields
    with another default (a second default would be a second truth)."""
    library: dict[str, dict] = {}
    for cls in LIBRARY:
        for name, (ftype, default) in _declared(cls).items():
            library.setdefault(name, {})[cls.__name__] = (ftype, default)
    clashes = []
    for name, owners in library.items():
        kinds = {(str(t), repr(d)) for t, d in owners.values()}
        if len(kinds) > 1 and name not in PER_COMMAND | {"lr"}:  # lr: two optimisers (denoiser, planner)
            clashes.append((name, owners))
    for label, cls, _ in _command_configs():
        if cls in LIBRARY:
            continue
        for name, (ftype, default) in _declared(cls).items():
            for owner, (lib_type, lib_default) in library.get(name, {}).items():
                if name not in PER_COMMAND and str(lib_type) == str(ftype) and lib_default != default:
                    clashes.append((label, name, owner, default, lib_default))
    assert not clashes, clashes


def test_the_planner_defaults_are_the_measured_ones():
    ppo = importlib.import_module("experiments.ppo")
    assert ppo.MainConfig().ppo == PPOConfig()
    assert (PPOConfig().lr, PPOConfig().ent_coef, PPOConfig().num_updates) == (3e-3, 0.003, 120)
    # The planner acts in the default space: the paper's order, only real groups, 5 DDIM steps a
    # clip and 20 for a scene's first clip (the environment's bank).
    assert EnvConfig().space == SpaceConfig()
    space = SpaceConfig()
    assert (space.order, space.layout, space.sampler.num_steps, space.first_clip_steps) == ("sequential", "packed", 5, 20)


@pytest.mark.parametrize("label, cls, aliases", _command_configs(), ids=[c[0] for c in _command_configs()])
def test_every_flag_has_a_meaning_and_round_trips(label, cls, aliases):
    parser = _parser(cls, aliases)
    text = parser.format_help()
    for action in parser._actions:
        if action.dest != "help":
            assert action.help, f"{label}: {action.option_strings} has no help text"
    assert "--" in text
    default = cli.dataclass_from_args(cls, parser.parse_args([]))
    assert default == cls()
    # The flags that rebuild a changed config give that config back.
    leaf = next(lf for lf in cli.leaves(cls) if lf.ftype in (int, float, str))
    value = leaf.default + "_x" if leaf.ftype is str else leaf.default + 1
    flag = cli._flag_names(list(cli.leaves(cls)))[leaf.path]
    changed = cli.dataclass_from_args(cls, parser.parse_args([f"--{flag}", str(value)]))
    argv = [a for flag in cli.command_flags(changed) for a in flag.split()]
    assert len(argv) == 2 and cli.dataclass_from_args(cls, parser.parse_args(argv)) == changed


def test_old_flag_names_still_work_and_choices_are_checked():
    ppo = importlib.import_module("experiments.ppo")
    generate = importlib.import_module("experiments.generate")
    config = cli.parse_config(ppo.MainConfig, ["--num-envs", "4", "--ddim-steps", "3", "--tau", "0.8",
                                               "--no-guidance", "--episode-clips", "5"])
    assert config.ppo.num_envs == 4 and config.env.space.sampler.num_steps == 3
    assert config.env.space.guidance.tau == 0.8 and not config.env.space.guidance.enabled
    assert config.env.episode_clips == 5
    train = cli.parse_config(TrainConfig, ["--steps", "7", "--bvh-dir", "x", "--cache-dir", "c", "--width", "64"])
    assert (train.steps, train.data.bvh_dir, train.data.cache, train.model.width) == (7, "x", "c", 64)
    assert cli.parse_config(DatasetConfig, ["--out", "c2"], aliases={"out": "cache"}).cache == "c2"
    with pytest.raises(SystemExit):
        cli.parse_config(generate.GenerateConfig, ["--order", "diagonal"])
    with pytest.raises(SystemExit):
        cli.parse_config(TrainConfig, ["--max-frames", "32"])  # derived from the data, not a setting
    assert cli.parse_config(generate.GenerateConfig, ["--order", "parallel"]).space.order == "parallel"


def test_metadata_of_earlier_releases_reads_into_the_nested_config():
    flat = {"bvh_dir": "duets", "data_dir": "cache", "window": 32, "width": 128, "steps": 1200, "prefix_prob": 0.5}
    config = train_config_from_meta(flat)
    assert (config.data.bvh_dir, config.data.cache, config.data.window) == ("duets", "cache", 32)
    assert config.model.width == 128 and config.steps == 1200
    assert train_config_from_meta(dataclasses.asdict(config)) == config
    assert cli.command_flags(config) == ["--data duets", "--cache cache", "--window 32", "--width 128",
                                         "--train-steps 1200"]


def test_the_jax_floor_is_what_the_dependencies_need():
    """pyproject's jax floor is at least every installed dependency's own jax floor (it was run:
    the suite's config, sampler and sharding tests pass on jax 0.10.0)."""
    import re
    import tomllib
    from importlib import metadata
    from pathlib import Path

    deps = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    floor = next(re.match(r"jax>=([0-9.]+)", d).group(1) for d in deps["dependencies"] if d.startswith("jax>="))
    as_tuple = lambda v: tuple(int(x) for x in v.split("."))  # noqa: E731
    for package in ("flax", "chex", "optax", "distrax", "gymnax"):
        for requirement in metadata.requires(package) or []:
            m = re.match(r"jax\s*(?:\(|)?\s*[^;]*?>=\s*([0-9.]+)", requirement)
            if m and requirement.startswith("jax") and "extra ==" not in requirement and "3.14" not in requirement:
                assert as_tuple(floor) >= as_tuple(m.group(1)), (package, requirement, floor)
    from jax.sharding import AxisType  # what mcia.sharding needs

    assert AxisType.Auto is not None


def test_recorded_config_writes_repository_paths_relative():
    from mcia.cli import REPO_ROOT, recorded
    from experiments.evaluate import EvaluateConfig

    config = EvaluateConfig(out="/elsewhere/table1", model=str(REPO_ROOT / "mcia" / "assets" / "salsa" / "model.msgpack"))
    record = recorded(config)
    assert record["model"] == "mcia/assets/salsa/model.msgpack"
    assert record["out"] == "/elsewhere/table1"  # outside the repository: kept as given
    assert record["characters"] == config.characters and record["seeds"] == config.seeds
