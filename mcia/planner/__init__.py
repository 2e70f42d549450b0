"""The transition planner (docs/METHOD.md §6): a permutation-aware policy network and PPO.

A trained planner is a checkpoint with ``meta["kind"] == "planner"`` (written by
``experiments.ppo``); :func:`load_policy` turns it into a scene policy
``(key, scene) -> actions [U]`` for ``mcia.interaction.scene.rollout``. :func:`policy_by_name` also
knows the fixed references: random re-grouping, keeping partners and the hand-made rule
:func:`hold_then_repair` ("dance a while, then change partners").
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp

from mcia import checkpoint
from mcia.interaction import env as E
from mcia.interaction import groups as G
from mcia.interaction import scene as SC
from mcia.interaction.env import scene_observations  # noqa: F401  (the planner's view of a scene)
from mcia.planner.network import Planner, PlannerConfig

DEFAULT_PLANNER_PATH = Path(__file__).resolve().parents[1] / "assets" / "planner" / "planner.msgpack"
RULE = "hold_then_repair"  # policy_by_name's name of the hand-made rule; "hold_then_repair:K" holds K clips


def rule_hold(div_tenure: int) -> int:
    """Clips the rule keeps a grouping under a reward whose novelty needs ``div_tenure`` clips
    together (at least 2: keeping one clip only is re-grouping at every clip)."""
    return max(div_tenure, 2)


RULE_HOLD = rule_hold(E.EnvConfig().div_tenure)  # the rule's hold when its name gives no K


def keep_action(obs: E.Observation) -> jax.Array:
    """The re-grouping that keeps everyone's partner, from the observation's partner matrix. -> []"""
    partner = jnp.where(obs.partner.sum(axis=1) > 0, jnp.argmax(obs.partner, axis=1), -1)
    return jnp.argmax((jnp.asarray(G.PARTNER) == partner[None]).all(axis=1)).astype(jnp.int32)


def hold_then_repair(obs: E.Observation, hold: int) -> jax.Array:
    """A hand-made reference, not learned: keep everyone's partner until the current grouping has
    lasted ``hold`` clips (its count in the unit's recent groupings), then change to the matching
    whose pairs were grouped together least in the novelty window (not the current grouping).
    What a simple "dance a while, then change partners" rule earns under the reward in use. -> []"""
    keep = keep_action(obs)
    partner = jnp.asarray(G.PARTNER)[: G.NUM_MATCHINGS]  # [3, 4]
    met = jnp.sum(jnp.take_along_axis(obs.met, partner.T, axis=1), axis=0)  # [3] met pairs (x2) per matching
    met = jnp.where(jnp.arange(G.NUM_MATCHINGS) == keep, jnp.inf, met)
    return jnp.where(obs.recent[keep] >= hold, jnp.argmin(met), keep).astype(jnp.int32)


def rule_policy(hold: int = RULE_HOLD):
    """:func:`hold_then_repair` as a scene policy ``(key, scene) -> actions [U]``: every unit
    keeps its grouping for ``hold`` clips, then moves to its least-met matching. The rollout's
    reach limit still holds a far unit's grouping, whatever the rule says."""
    if hold < 1:
        raise ValueError(f"{RULE}: hold must be >= 1 clip, got {hold}")

    def policy(key, scene):
        del key  # deterministic
        return jax.vmap(lambda o: hold_then_repair(o, hold))(scene_observations(scene, 1))

    return policy


def parse_rule(name: str, flag: str = "--planner") -> int | None:
    """``"hold_then_repair"`` -> RULE_HOLD, ``"hold_then_repair:K"`` -> K, any other name -> None;
    a clear error for a bad K."""
    if name != RULE and not name.startswith(RULE + ":"):
        return None
    text = name[len(RULE) + 1:] if ":" in name else str(RULE_HOLD)
    if not text.isdigit() or int(text) < 1:
        raise ValueError(f"{flag} {name!r}: the rule's hold after ':' must be a whole number of clips >= 1")
    return int(text)


def load_planner(path: str | Path) -> tuple[Planner, dict, dict]:
    """-> (network, params, meta) of a planner checkpoint; a clear error for other files."""
    path = Path(path)
    raw, meta = checkpoint.load(path)
    if meta.get("kind") != "planner":
        raise ValueError(f"{path}: not a planner checkpoint (kind {meta.get('kind')!r})")
    cfg = PlannerConfig(**meta["planner"])
    network = Planner(cfg)
    return network, raw["params"], meta


def load_policy(path: str | Path = DEFAULT_PLANNER_PATH, greedy: bool = True, reach_m: float | None = None):
    """A scene policy ``(key, scene) -> actions [U]`` from a planner checkpoint: the most
    likely re-grouping per unit (``greedy``) or a sample. ``reach_m``: the reach limit of the
    rollout the policy runs in (``scene.rollout``'s), which the planner's observation marks; None:
    the limit the planner was trained with."""
    network, params, meta = load_planner(path)
    params = jax.tree_util.tree_map(jnp.asarray, params)
    episode_clips = int(meta.get("episode_clips", E.EnvConfig().episode_clips))
    action_set = planner_action_set(meta)

    window = int(meta.get("novelty_window", E.EnvConfig().novelty_window))
    # Where the planner may only keep a grouping: the rollout's limit, for the observation to show what
    # the rollout allows (a unit out of its reach keeps its grouping whatever the policy says); by
    # default the training's (a planner from before the reach limit: the default).
    reach_m = float(meta.get("reach_m", SC.REACH_M)) if reach_m is None else float(reach_m)

    def policy(key, scene):
        if scene.memory.shape[1] != window:  # static: raised while tracing
            raise ValueError(f"{path}: the planner was trained with a novelty window of {window} clips; the scene "
                             f"remembers {scene.memory.shape[1]} (scenes use groups.NOVELTY_WINDOW)")
        obs = scene_observations(scene, episode_clips, action_set, reach_m)
        pi, _ = jax.vmap(lambda o: network.apply(params, o))(obs)
        return pi.mode() if greedy else pi.sample(seed=key)

    return policy


def planner_action_set(meta: dict) -> str:
    """The action set (``groups.ACTION_SETS``) a planner checkpoint was trained with; checkpoints
    from before action sets name it by ``matchings_only``."""
    return str(meta.get("actions", "matchings" if meta.get("matchings_only", False) else "all"))


def policy_by_name(planner: str, matchings_only: bool = False, flag: str = "--planner",
                   reach_m: float | None = None):
    """A scene policy ``(key, scene) -> actions [U]`` by name: ``"learned"`` (the shipped planner,
    greedy), ``"random"`` (uniform re-groupings; ``matchings_only``: the three perfect matchings),
    ``"keep"`` (everyone keeps their partner), ``"hold_then_repair[:K]"`` (the hand-made rule,
    :func:`rule_policy`, K clips, default RULE_HOLD: the reward's div_tenure, at least 2), or the
    path of a planner checkpoint; ``flag``: the command-line flag a bad name is reported under;
    ``reach_m``: the rollout's reach limit, which a learned planner's observation marks (None: the
    one it was trained with; see :func:`load_policy`)."""
    if planner == "random":
        return lambda k, s: SC.random_policy(k, s, matchings_only)
    if planner == "keep":
        return SC.keep_policy
    hold = parse_rule(planner, flag)
    if hold is not None:
        return rule_policy(hold)
    path = DEFAULT_PLANNER_PATH if planner == "learned" else Path(planner)
    if not path.is_file():
        raise ValueError(f"{flag} {planner!r}: not 'learned', 'random', 'keep', "
                         f"'{RULE}[:K]' or a planner checkpoint file")
    return load_policy(path, reach_m=reach_m)

