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

from mcia.evaluation import episodes as EV
from mcia.interaction import scene as SC
from mcia.interaction.space import SpaceConfig
from mcia.planner import policy_by_name

# The paper's rows (Table 1) under the paper's names, and three controls:
# InterGen: independent pairs, each in its own frame at the origin (what a two-character model
#   does when it knows nothing of the others); InterGen†: the coordinatable space with random
#   re-grouping; Ours: the space driven by the learned planner; independent_pairs_grid:
#   independent pairs started on the grid; keep_partners: the space with guidance and nobody
#   re-grouping (separates guidance-made jerk from planning); random_matchings: the space with random
#   re-grouping over the three matchings only, so every dancer always has a real partner as under the
#   planner's action set (InterGen†'s uniform choice over all ten leaves someone alone at 7 of them).
METHODS = ("InterGen", "InterGen†", "Ours", "independent_pairs_grid", "keep_partners", "random_matchings")
Method = Literal["InterGen", "InterGen†", "Ours", "independent_pairs_grid", "keep_partners", "random_matchings"]
INDEPENDENT = ("InterGen", "independent_pairs_grid")  # no cross-group guidance, nobody re-groups
# The paper's Table 1 (one number per method; the paper does not say the scene size).
PAPER_TABLE1 = {"InterGen": {"TS": 0.073, "HD": 0.567}, "InterGen†": {"TS": 0.117, "HD": 1.578},
                "Ours": {"TS": 0.071, "HD": 1.963}}


def space_for(method: str, space: SpaceConfig) -> SpaceConfig:
    """The method's interaction space: the cross-group guidance is off for independent pairs, and
    for every method when the caller turned it off (``--no-guidance``: an ablation, not a method)."""
    guidance = dataclasses.replace(space.guidance, enabled=space.guidance.enabled and method not in INDEPENDENT)
    return dataclasses.replace(space, guidance=guidance)


def spacing_for(method: str, spacing: float) -> float:
    """Grid spacing of the start layout: 0 puts every pair at the origin in its own frame (InterGen)."""
    return 0.0 if method == "InterGen" else spacing


def policy_for(method: str, planner: str, reach_m: float | None = None):
    """The method's scene policy; ``planner`` names the learned one (see ``policy_by_name``), and
    ``reach_m`` is the rollout's reach limit its observation marks (None: its training's)."""
    if method in INDEPENDENT or method == "keep_partners":
        return SC.keep_policy
    if method == "InterGen†":
        return SC.random_policy
    if method == "random_matchings":
        return lambda key, scene: SC.random_policy(key, scene, matchings_only=True)
    if method != "Ours":
        raise ValueError(f"unknown method {method!r}; known: {list(METHODS)}")
    return policy_by_name(planner, reach_m=reach_m)


def run_method(net, method: str, characters: int, clips: int, space: SpaceConfig, spacing: float, policy, keys,
               mesh=None, keep_episodes: bool = False, radii=None, met_penalty_m: float = SC.MET_PENALTY_M,
               reach_m: float = SC.REACH_M):
    """Compile and run one (method, size) batch over seed ``keys [K]`` (``radii``: the contact
    metric's capsule radii; ``met_penalty_m``: how units re-form; ``reach_m``: beyond it a unit
    keeps its grouping). -> (metrics ``[K]``, episodes or None, compile seconds, run seconds)."""
    evaluate = EV.make_evaluator(characters, clips, policy, space_for(method, space),
                                 spacing=spacing_for(method, spacing), keep_episodes=keep_episodes, mesh=mesh,
                                 radii=radii, met_penalty_m=met_penalty_m, reach_m=reach_m)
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
