"""The scene methods that Tables 1 and 2 compare, and running one of them over a batch of seeds.

A method is an interaction space (guidance on or off), a start layout (pairs on the grid, or
each pair at the origin in its own frame) and a policy (keep partners, random re-grouping, a
planner). :func:`run_method` compiles a method's seeds as one ``jit(vmap)`` call
(:func:`mcia.evaluation.episodes.make_evaluator`) and reports compile and run time apart.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Literal

import jax

from mcia.data.dataset import prepare
from mcia.diffusion.train import train_config_from_meta
from mcia.evaluation import episodes as EV
from mcia.interaction import scene as SC
from mcia.interaction.space import SpaceConfig
from mcia.planner import policy_by_name

METHODS = ("independent_pairs", "independent_pairs_origin", "random_planning", "learned_planner")
Method = Literal["independent_pairs", "independent_pairs_origin", "random_planning", "learned_planner"]


def space_for(method: str, space: SpaceConfig) -> SpaceConfig:
    """The method's interaction space: the cross-group guidance is off for independent pairs."""
    guidance = dataclasses.replace(space.guidance, enabled=not method.startswith("independent_pairs"))
    return dataclasses.replace(space, guidance=guidance)


def spacing_for(method: str, spacing: float) -> float:
    """Grid spacing of the start layout: 0 puts every pair at the origin in its own frame."""
    return 0.0 if method == "independent_pairs_origin" else spacing


def policy_for(method: str, planner: str):
    """The method's scene policy; ``planner`` names the learned one (see ``policy_by_name``)."""
    if method.startswith("independent_pairs"):
        return SC.keep_policy
    if method == "random_planning":
        return SC.random_policy
    return policy_by_name(planner)


def data_jerk_for(model, data_dir: str, cache_dir: str) -> tuple[float, str]:
    """The data's mean jerk from the model's own held-out windows (its training data unless
    ``data_dir`` names another source). -> (mean jerk, source directory)."""
    data = train_config_from_meta(model.meta.get("train_config", {})).data
    data = dataclasses.replace(data, bvh_dir=data_dir or data.bvh_dir, cache=cache_dir,
                               test_trials=tuple(model.meta.get("data", {}).get("test_pairs", ())))
    dataset, _, _ = prepare(data)
    windows, valid = (dataset.test, dataset.test_valid) if len(dataset.test) else (dataset.train, dataset.train_valid)
    return EV.data_mean_jerk(windows, valid), data.bvh_dir


def run_method(net, method: str, characters: int, clips: int, space: SpaceConfig, spacing: float, policy, keys,
               mesh=None, keep_episodes: bool = False):
    """Compile and run one (method, size) batch over seed ``keys [K]``.
    -> (metrics ``[K]``, episodes or None, compile seconds, run seconds)."""
    evaluate = EV.make_evaluator(characters, clips, policy, space_for(method, space),
                                 spacing=spacing_for(method, spacing), keep_episodes=keep_episodes, mesh=mesh)
    t0 = time.time()
    compiled = evaluate.lower(net, keys).compile()
    compile_s = time.time() - t0
    t0 = time.time()
    out = jax.block_until_ready(compiled(net, keys))
    run_s = time.time() - t0
    metrics, episodes = out if keep_episodes else (out, None)
    return metrics, episodes, compile_s, run_s


def fmt(mean, std=None, digits: int = 3) -> str:
    """``mean ± std`` for a table cell (— when missing)."""
    if mean is None:
        return "—"
    return f"{mean:.{digits}f}" + (f" ± {std:.{digits}f}" if std is not None else "")
