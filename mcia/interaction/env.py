"""Transition planning as an MDP (the paper's Sec. 5), gymnax-shaped: ``reset(key, params)`` and
``step(key, state, action, params)`` are pure functions over pytree state; ``step`` is
``step_env`` followed by the auto-reset; ``default_params``, ``action_space`` and
``observation_space`` are gymnax's, so gymnax wrappers plug in.

Two worlds share the reward, the observation and the first-clip bank:

- :class:`SceneEnv` (what ``experiments.ppo`` trains in) is the world Table 1 judges the
  planner in: a scene of ``EnvConfig.scene_characters`` characters whose pairs start on the
  evaluation's grid (``spacing`` metres, random headings), grouped into four-character units by
  the greedy distance strategy and re-formed before every clip, every unit keeping its distance
  from the other units' characters through the cross-group guidance. Every unit is an agent of
  one shared policy: actions, rewards and observations have a leading ``[U]`` units axis.
- :class:`InteractionEnv` is one four-character unit alone (two pairs ``pair_distance`` apart,
  nothing around them): the environment of the speed benchmarks and the reward-variance study.

Either way the first clips come from a bank of windows the model generated with nothing
observed (drawn once, ahead of training, so that the auto-reset inside ``step`` costs a gather
rather than a second generation), each pair placed at its position and heading. ``step_env``
generates the next clip under the chosen re-groupings with the interaction space, and
:func:`reward` scores it (eqs. 13-15).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import TYPE_CHECKING, NamedTuple

import chex
import jax
import jax.numpy as jnp
from flax import struct

if TYPE_CHECKING:  # gymnax's package import creates jnp arrays: imported where used, after jax.distributed
    from gymnax.environments import spaces

from mcia import representation as rep
from mcia.data.skeleton import FPS, PELVIS
from mcia.diffusion import sampler as smp
from mcia.diffusion.net import Net
from mcia.interaction import groups as G
from mcia.interaction import scene as SC
from mcia.interaction.guidance import Targets
from mcia.interaction.space import SpaceConfig, unit_clip

SEAM_HALF = 5  # frames each side of the seam in r_smooth ("ten frames at the transition")
# The planner's world is the default interaction space (generation's too); Table 1 judges the
# planner in this same space.
PLANNING_SPACE = SpaceConfig()
NOVELTY = ("grouping", "partners")  # what r_div calls novel (EnvConfig.novelty)
PAPER_REWARD = {"novelty": "grouping", "div_tenure": 1, "div_weight": 1.0}  # eqs. 13-15 as written (EnvConfig fields)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static settings of the planning environment (changing one recompiles)."""

    space: SpaceConfig = PLANNING_SPACE  # the interaction space the planner acts in
    episode_clips: int = 6  # clips generated per episode after the first
    novelty_window: int = G.NOVELTY_WINDOW  # previous groupings r_div (eq. 15) compares with
    scene_characters: int = 16  # SceneEnv: characters of a training scene (Table 1's larger size; 4: one unit)
    spacing: float = SC.PAIR_SPACING  # SceneEnv: metres between neighbouring pairs at reset (evaluation's grid)
    # SceneEnv: when units re-form, dancers who met count as this many metres farther apart (0: distance alone)
    met_penalty_m: float = SC.MET_PENALTY_M
    # SceneEnv: a unit whose dancers stand farther apart than this (m) keeps its grouping, whatever
    # the action (0: no limit); the planner sees only its current grouping allowed there
    reach_m: float = SC.REACH_M
    pair_distance: float = 1.5  # InteractionEnv: metres between the two pairs' origins at reset
    bank_size: int = 32  # first-clip windows generated ahead of training
    # what the planner chooses from (groups.ACTION_SETS): "all" 10 re-groupings, the 3 "matchings",
    # or "partnered" (every real character gets a real partner wherever its unit has one; the
    # environment itself carries out any action, so random re-grouping stays over all 10). The
    # default is the measured choice (docs/DECISIONS.md, "A planner that keeps real partners"):
    # with all 10, PPO in the foot-locked world learns to dance alone; the paper's set is "all".
    actions: str = "partnered"
    # what r_div (eq. 15) calls novel: "grouping" (a re-grouping not used in the window, the paper's
    # words read literally) or "partners" (someone gets a partner not met in the window; dancing alone
    # is never novel). The default, with div_tenure 3, is the measured choice (docs/DECISIONS.md, "A
    # novelty that has to be earned" and "Three clips together"); novelty "grouping", div_tenure 1 is
    # the paper's reward.
    novelty: str = "partners"
    div_weight: float = 1.0  # lambda_div, the weight of r_div in r = r_smooth + lambda_div r_div (the paper: 1)
    # clips a character's grouping must have lasted for leaving it to earn r_div (a change earns the
    # share of the unit's real characters that had been together that long); 1: always, eq. 15 as written.
    # 3 (at most novelty_window): TS(Ours) < TS(InterGen†) shown at N = 4 and 16, where 2 did not show it
    div_tenure: int = 3

    def __post_init__(self):
        if self.episode_clips < 1 or self.novelty_window < 1 or self.bank_size < 1:
            raise ValueError(f"EnvConfig: episode_clips, novelty_window and bank_size must be >= 1, got "
                             f"{self.episode_clips}, {self.novelty_window}, {self.bank_size}")
        if self.scene_characters < 2 or self.scene_characters % 2:
            raise ValueError(f"EnvConfig: scene_characters must be an even number >= 2 (pairs), got {self.scene_characters}")
        if self.novelty not in NOVELTY:
            raise ValueError(f"EnvConfig: novelty must be one of {NOVELTY}, got {self.novelty!r}")
        if not 1 <= self.div_tenure <= self.novelty_window:
            raise ValueError(f"EnvConfig: div_tenure must be in 1 .. novelty_window ({self.novelty_window}: "
                             f"tenure is counted in the novelty memory), got {self.div_tenure}")
        SC.check_metres(self.met_penalty_m, "EnvConfig: met_penalty_m")
        SC.check_metres(self.reach_m, "EnvConfig: reach_m", " (0: no limit)")
        if self.div_weight < 0:
            raise ValueError(f"EnvConfig: div_weight (lambda_div) must be >= 0, got {self.div_weight}")
        if self.actions not in G.ACTION_SETS:
            raise ValueError(f"EnvConfig: actions must be one of {G.ACTION_SETS}, got {self.actions!r}")


@struct.dataclass
class EnvParams:
    """Arrays the environment reads (a pytree: an argument of compiled functions)."""

    net: Net
    bank: jax.Array  # [B, 2, W, 262] canonical first-clip windows (generated unobserved)
    smooth_sigma2: jax.Array  # sigma^2 of r_smooth (eq. 14), see calibrate_smooth_sigma2


class EnvState(NamedTuple):
    window: jax.Array  # [4, W, 262] world features of the last clip
    action: jax.Array  # int: the current grouping
    recent: jax.Array  # [K] previous groupings, most recent first (-1 = none yet)
    t: jax.Array  # clips generated in this episode (after the first)
    episode_return: jax.Array


OBS_POSE_FRAMES = (-1, -6)  # frames of the last clip whose poses the observation carries


class Observation(NamedTuple):
    """The unit's last clip, translation and rotation free.

    ``pelvis`` and ``facing`` are in the unit's frame (:func:`unit_frame`: its origin is the
    pelvises' centroid, its heading that of the summed facings, which is arbitrary for two
    couples facing each other); only heading-free functions of them are read: the distances,
    facings and bearings between characters and each character's offset from the centroid in its
    own frame (:attr:`characters`, the planner's pair features). ``velocity`` and ``poses`` are in
    each character's own frame (its pelvis, its facing), so no feature depends on the unit heading.
    """

    pelvis: jax.Array  # [4, 2] horizontal pelvis position at the last frame, unit frame (m)
    facing: jax.Array  # [4, 2] horizontal facing direction at the last frame, unit frame (unit)
    velocity: jax.Array  # [4, 2] horizontal pelvis velocity over the last 5 frames, own frame (m/s)
    poses: jax.Array  # [4, 66 * len(OBS_POSE_FRAMES)] pelvis-relative joints at OBS_POSE_FRAMES, own frame (m)
    partner: jax.Array  # [4, 4] 1 where two characters are partners now
    recent: jax.Array  # [10] how often each re-grouping was used in the novelty window
    progress: jax.Array  # [] t / episode_clips
    met: jax.Array  # [4, 4] 1 where two characters were grouped together within the novelty window
    allowed: jax.Array  # [10] 1 for the re-groupings the planner may choose (groups.allowed_actions)

    @property
    def characters(self) -> jax.Array:
        """Every per-character feature side by side, each in the character's own frame: the
        centroid's offset (m), the velocity and the poses. ``[4, 4 + 66 * len(OBS_POSE_FRAMES)]``."""
        return jnp.concatenate([in_own_frame(-self.pelvis, self.facing), self.velocity, self.poses], axis=-1)


def in_own_frame(vectors: jax.Array, facing: jax.Array) -> jax.Array:
    """Horizontal ``vectors [..., 2]`` (x, z) in the frame of ``facing [..., 2]`` (unit, x z): the
    components (sideways, forward), the same whatever common frame both were given in."""
    side = facing[..., 1] * vectors[..., 0] - facing[..., 0] * vectors[..., 1]
    forward = jnp.sum(facing * vectors, axis=-1)
    return jnp.stack([side, forward], axis=-1)


def seam_jerk_energy(positions: jax.Array, seam: int, half: int = SEAM_HALF) -> jax.Array:
    """``D``: mean ``|acc[f+1] - acc[f]|^2`` (m/s^2) over joints and frames ``seam - half ..
    seam + half``. positions ``[..., F, 22, 3]`` -> ``[...]``."""
    acc = (positions[..., 2:, :, :] - 2 * positions[..., 1:-1, :, :] + positions[..., :-2, :, :]) * float(FPS) ** 2
    d = acc[..., 1:, :, :] - acc[..., :-1, :, :]  # d[k] relates frames k+1, k+2
    lo = max(seam - half - 1, 0)
    hi = seam + half - 1
    return jnp.mean(jnp.sum(d[..., lo:hi, :, :] ** 2, axis=-1), axis=(-1, -2))


def unit_frame(positions: jax.Array) -> rep.CanonicalFrame:
    """The unit's frame from its characters' last pose ``[4, 22, 3]``: centroid of the pelvises,
    heading of the summed facing directions (permutation invariant)."""
    centre = jnp.mean(positions[:, PELVIS], axis=0) * jnp.array([1.0, 0.0, 1.0])
    facing = jnp.sum(rep.facing_direction(positions), axis=0)
    yaw = jnp.arctan2(facing[0], facing[2] + 1e-6)
    return rep.CanonicalFrame(yaw, centre)


def observe(state: EnvState, episode_clips: int, met: jax.Array | None = None,
            allowed: jax.Array | None = None) -> Observation:
    """The unit's observation; ``episode_clips`` scales the progress feature. met ``[4, 4]``:
    who was grouped with whom in the novelty window (None: read from ``state.recent``, a lone
    unit's groupings; a scene passes its characters' memory, :func:`met_matrix`); allowed
    ``[10]``: the actions the planner may choose (None: all)."""
    pos = rep.features_to_positions(state.window)  # [4, W, 22, 3]
    frame = unit_frame(pos[:, -1])
    local = rep.to_canonical(pos, frame)
    xz = jnp.array([0, 2])
    # Each character's own frame: its pelvis and facing at the last frame.
    own_facing = rep.facing_direction(pos[:, -1])  # [4, 3]
    own = rep.CanonicalFrame(jnp.arctan2(own_facing[:, 0], own_facing[:, 2]), pos[:, -1, PELVIS])
    mine = jax.vmap(rep.to_canonical)(pos, own)  # [4, W, 22, 3]
    velocity = (mine[:, -1, PELVIS] - mine[:, -6, PELVIS])[:, xz] * (float(FPS) / 5.0)
    poses = [(mine[:, f] - mine[:, f, PELVIS:PELVIS + 1] * jnp.array([1.0, 0.0, 1.0])).reshape(4, -1)
             for f in OBS_POSE_FRAMES]
    p = jnp.asarray(G.PARTNER)[state.action]
    partner = (p[:, None] == jnp.arange(4)[None, :]).astype(jnp.float32)
    valid = state.recent >= 0
    recent = jnp.sum((state.recent[:, None] == jnp.arange(G.NUM_ACTIONS)[None]) * valid[:, None], axis=0)
    met = met_matrix(jnp.arange(4), recent_mates(state.recent)) if met is None else met
    return Observation(local[:, -1, PELVIS, xz], rep.facing_direction(local[:, -1])[:, xz], velocity,
                       jnp.concatenate(poses, axis=-1), partner, recent.astype(jnp.float32),
                       jnp.minimum(state.t, episode_clips).astype(jnp.float32) / episode_clips,
                       jnp.asarray(met, jnp.float32),
                       G.allowed_actions("all") if allowed is None else jnp.asarray(allowed, jnp.float32))


def recent_mates(recent: jax.Array) -> jax.Array:
    """A lone unit's memory in the scene's form: ``[4, K]`` the (local) character each was grouped
    with in each of its recent groupings ``recent [K]`` (-1 alone; ``SC.NO_MEMORY`` where there is
    no grouping yet)."""
    mates = jnp.asarray(G.PARTNER)[jnp.maximum(recent, 0)].T  # [4, K]
    return jnp.where(recent[None, :] >= 0, mates, SC.NO_MEMORY).astype(jnp.int32)


met_matrix = SC.met_matrix  # a unit's [4, 4] from its members and their memory


def new_partner(members: jax.Array, memory: jax.Array, action: jax.Array, real: jax.Array | None = None) -> jax.Array:
    """Whether re-grouping ``action`` gives some real member a real partner it was grouped with in
    none of its memory entries (the ``"partners"`` novelty of r_div). members ``[4]``, memory
    ``[4, K]`` as :func:`met_matrix`, real ``[4]`` (None: all). -> bool ``[]``."""
    local = jnp.asarray(G.PARTNER)[action]  # [4] local partner, -1 alone
    mate = jnp.where(local >= 0, members[jnp.maximum(local, 0)], -1)
    real = jnp.ones(4) if real is None else jnp.asarray(real)
    paired = (local >= 0) & (real > 0) & (real[jnp.maximum(local, 0)] > 0)
    return (paired & ~(memory == mate[:, None]).any(axis=-1)).any()


def tenure(memory: jax.Array) -> jax.Array:
    """Clips each character has been in its current grouping: the length of the run of its
    newest memory entries equal to the newest (at most the memory's length). memory ``[..., K]``
    newest first (a scene's ``[C, K]``, :func:`recent_mates`' ``[4, K]``). -> int ``[...]``."""
    same = jnp.cumprod(memory == memory[..., :1], axis=-1)
    return jnp.sum(same, axis=-1).astype(jnp.int32)


def tenure_share(tenures: jax.Array, div_tenure: int, real: jax.Array | None = None) -> jax.Array:
    """The share of r_div a change earns: the share of (real) members whose grouping has lasted at
    least ``div_tenure`` clips. tenures ``[4]``, real ``[4]`` (None: all). -> ``[]``."""
    return real_mean((tenures >= div_tenure).astype(jnp.float32), real)


def real_mean(values: jax.Array, real: jax.Array | None = None) -> jax.Array:
    """Mean of ``values [4]`` over the real members (weights ``real [4]``; None: all four). -> ``[]``."""
    real = jnp.ones_like(values) if real is None else jnp.asarray(real, values.dtype)
    return jnp.sum(values * real) / jnp.maximum(jnp.sum(real), 1.0)


def place_first_clip(key: jax.Array, params: EnvParams, pair_distance: float) -> jax.Array:
    """Two bank windows placed in the world: pair 0 at the origin, pair 1 ``pair_distance`` away
    in a random direction, each with a random heading. -> ``[4, W, 262]`` world features."""
    k_pick, k_yaw, k_dir = jax.random.split(key, 3)
    pick = jax.random.randint(k_pick, (2,), 0, params.bank.shape[0])
    yaw = jax.random.uniform(k_yaw, (2,), minval=-jnp.pi, maxval=jnp.pi)
    direction = jax.random.uniform(k_dir, (), minval=-jnp.pi, maxval=jnp.pi)
    offset = pair_distance * jnp.array([jnp.sin(direction), 0.0, jnp.cos(direction)])
    origins = jnp.stack([jnp.zeros(3), offset])
    windows = jax.vmap(lambda w, y, o: rep.features_to_world(w, rep.CanonicalFrame(y, o)))(
        params.bank[pick], yaw, origins)  # [2 pairs, 2, W, 262]
    return windows.reshape((4,) + windows.shape[2:])


def reward(window: jax.Array, seam: int, recent: jax.Array, action: jax.Array,
           smooth_sigma2: jax.Array, div_weight: float = 1.0, real: jax.Array | None = None,
           novel: jax.Array | None = None, earned: jax.Array | float = 1.0) -> tuple[jax.Array, dict]:
    """The planner's reward for a unit's new clip (eqs. 13-15): ``r = r_smooth + lambda_div r_div``
    (``div_weight`` = lambda_div; the paper's sum is lambda_div = 1),

        r_smooth = exp(-D / sigma^2)                                              (eq. 14)
        D = mean over (real) characters, joints and frames seam-5 .. seam+5 of |acc[f+1] - acc[f]|^2
        r_div = s if action is novel, else 0                                      (eq. 15)
        s = share of the (real) members with tenure >= T          (``earned``; T = EnvConfig.div_tenure)

    with tenure the clips each member has spent in the grouping it leaves (:func:`tenure`). T = 1
    (the default) gives s = 1: eq. 15 as the paper writes it. With T > 1 a change earns the
    novelty only when it ends a grouping that lasted T clips: re-grouping at every clip earns
    nothing, every T clips earns 1 / T a clip, so keeping partners is part of what is paid for.

    "Novel" is by default eq. 15 read literally: the re-grouping is not among the unit's recent
    groupings ``recent``; ``novel`` (bool) overrides it (``EnvConfig.novelty = "partners"``:
    :func:`new_partner`, someone gets a partner not met in the window).

    acc in m/s^2 of the world joint positions. window ``[4, W, 262]`` world features whose
    frame ``seam`` is the first generated one; recent ``[K]`` (-1 = none); real ``[4]`` weights
    of the characters in D (None: all four; a scene's fillers are not real). -> (r, parts).
    """
    energy = seam_jerk_energy(rep.features_to_positions(window), seam)  # [4]
    d = real_mean(energy, real)
    r_smooth = jnp.exp(-d / smooth_sigma2)
    novel = ~(recent == action).any() if novel is None else novel
    r_div = jnp.asarray(novel).astype(jnp.float32) * jnp.asarray(earned, jnp.float32)
    return r_smooth + div_weight * r_div, {"r_smooth": r_smooth, "r_div": r_div, "seam_jerk": d}


class InteractionEnv:
    """The environment; holds only static things (its :class:`EnvConfig`)."""

    def __init__(self, config: EnvConfig = EnvConfig()):
        self.config = config

    @property
    def space(self) -> SpaceConfig:
        return self.config.space

    @property
    def allowed(self) -> jax.Array:
        """``[10]`` the actions a lone (all-real) unit's planner may choose (``config.actions``)."""
        return G.allowed_actions(self.config.actions)

    @property
    def action_shape(self) -> tuple[int, ...]:
        """Shape of one environment's action (and reward): ``()``, a single agent."""
        return ()

    def current_actions(self, state: EnvState) -> jax.Array:
        """The grouping in force before the next step (what a new action is a transition from)."""
        return state.action

    def action_space(self, params: EnvParams | None = None) -> spaces.Discrete:
        from gymnax.environments import spaces

        return spaces.Discrete(G.NUM_ACTIONS)

    def observation_space(self, params: EnvParams | None = None) -> spaces.Dict:
        from gymnax.environments import spaces

        per = lambda d, lo=-jnp.inf, hi=jnp.inf: spaces.Box(lo, hi, (G.NUM_CHARACTERS, d), jnp.float32)  # noqa: E731
        return spaces.Dict({
            "pelvis": per(2), "facing": per(2, -1.0, 1.0), "velocity": per(2),
            "poses": per(66 * len(OBS_POSE_FRAMES)), "partner": per(G.NUM_CHARACTERS, 0.0, 1.0),
            "recent": spaces.Box(0.0, float(self.config.novelty_window), (G.NUM_ACTIONS,), jnp.float32),
            "progress": spaces.Box(0.0, 1.0, (), jnp.float32),
            "met": per(G.NUM_CHARACTERS, 0.0, 1.0),
            "allowed": spaces.Box(0.0, 1.0, (G.NUM_ACTIONS,), jnp.float32),
        })

    @functools.cached_property
    def default_params(self) -> EnvParams:
        """Parameters from the shipped two-character model (generates the first-clip bank and
        calibrates sigma^2: tens of seconds on a CPU, once per environment object)."""
        from mcia.diffusion import pretrained

        return make_params(self, pretrained.load_default().net(), jax.random.PRNGKey(77), jax.random.PRNGKey(78))

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[Observation, EnvState]:
        window = place_first_clip(key, params, self.config.pair_distance)
        recent = jnp.full((self.config.novelty_window,), -1, jnp.int32).at[0].set(0)
        state = EnvState(window, jnp.int32(0), recent, jnp.int32(0), jnp.float32(0.0))
        return observe(state, self.config.episode_clips, allowed=self.allowed), state

    def step_env(self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams):
        """The unit's next clip under ``action``. -> (obs, state, reward, done, info)."""
        space = self.config.space
        action = jnp.asarray(action, jnp.int32)
        history = state.window[:, -space.observed:]
        none = Targets(jnp.zeros((0, space.window, 2)), jnp.zeros((0,)))
        clip = unit_clip(params.net, key, history, jnp.ones(4), action, none, space)
        memory = recent_mates(state.recent)
        novel = new_partner(jnp.arange(4), memory, action) if self.config.novelty == "partners" else None
        earned = tenure_share(tenure(memory), self.config.div_tenure)
        r, parts = reward(clip.windows, space.observed, state.recent, action, params.smooth_sigma2,
                          self.config.div_weight, novel=novel, earned=earned)
        # The seam as the model made it (before seam blending), for measuring what the reward sees.
        parts["seam_jerk_raw"] = jnp.mean(seam_jerk_energy(rep.features_to_positions(clip.raw_windows), space.observed))
        recent = jnp.concatenate([action[None], state.recent[:-1]])
        t = state.t + 1
        done = t >= self.config.episode_clips
        stepped = EnvState(clip.windows, action, recent, t, state.episode_return + r)
        info = dict(parts, episode_return=stepped.episode_return, transitions=G.transitions(state.action, action),
                    actions=action)
        return observe(stepped, self.config.episode_clips, allowed=self.allowed), stepped, r, done, info

    def step(self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams):
        """``step_env``, then the auto-reset when the episode ends. -> (obs, state, reward, done, info)."""
        k_step, k_reset = jax.random.split(key)
        obs_step, stepped, r, done, info = self.step_env(k_step, state, action, params)
        obs_reset, fresh = self.reset(k_reset, params)
        pick = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(done, x, y), a, b)  # noqa: E731
        return pick(obs_reset, obs_step), pick(fresh, stepped), r, done, info


def scene_observations(scene: SC.Scene, episode_clips: int, action_set: str = "all",
                       reach_m: float = SC.REACH_M) -> Observation:
    """Each unit's observation of a running scene, as :func:`observe` builds a unit's (episode
    progress from the scene's clip count; the novelty counts from its characters' memory,
    :func:`SC.unit_recent`; the allowed actions of ``action_set`` from which members are real, and
    only the current grouping for a unit out of reach, :func:`SC.out_of_reach` with ``reach_m``).
    -> leading axis ``[U]``."""
    actions = SC.unit_actions(scene.partner, scene.units)
    windows = scene.window[scene.units]  # [U, 4, W, 262]

    def one(window, action, recent, members, far):
        met = met_matrix(members, scene.memory[members])
        allowed = G.allowed_actions(action_set, scene.real[members])
        allowed = jnp.where(far, jax.nn.one_hot(action, G.NUM_ACTIONS, dtype=allowed.dtype), allowed)
        return observe(EnvState(window, action, recent, scene.clip, jnp.float32(0.0)), episode_clips, met, allowed)

    return jax.vmap(one)(windows, actions, SC.unit_recent(scene), scene.units, SC.out_of_reach(scene, reach_m))


class SceneState(NamedTuple):
    scene: SC.Scene  # the running scene (its ``units`` are the ones the next clip is generated with)
    episode_return: jax.Array  # [] sum over the episode's clips of the units' mean reward


class SceneEnv(InteractionEnv):
    """The planner's training world, the one ``experiments.evaluate`` judges it in.

    A scene of ``config.scene_characters`` characters: at reset its pairs stand on the evaluation's
    grid (:func:`SC.placement_frames`, ``config.spacing`` metres, a random heading per pair),
    each holding a first clip from the bank, and the units are formed greedily by distance
    (:func:`SC.scene_units`). A step generates every unit's next clip at once
    (:func:`SC.scene_clip`: the units guided away from each other's characters, as in a
    rollout) under ``actions [U]``, then re-forms the units (every ``SC.REFORM_EVERY`` clips, as
    :func:`SC.rollout` does) so that the next observation is of the units the next actions apply
    to. A unit whose dancers stand farther apart than ``config.reach_m`` keeps its grouping
    whatever its action (:func:`SC.within_reach`, as in a rollout), and its observation allows
    only that. Every unit is an agent of one shared policy: the observation has a leading ``[U]`` axis
    (:func:`scene_observations`), the reward is per unit (:func:`reward` on the unit's raw clip,
    the motion as the model made it, with the unit's recent re-groupings from its characters'
    memory), ``done`` is the scene's. Because units are re-formed, unit ``u``'s next observation
    is in general another group's: a value bootstrapped from it estimates a similar group's
    return, the usual approximation of parameter sharing with independent agents.
    """

    def __init__(self, config: EnvConfig = EnvConfig()):
        super().__init__(config)
        self.capacity = SC.capacity_for(config.scene_characters)

    @property
    def units(self) -> int:
        return self.capacity // 4

    @property
    def action_shape(self) -> tuple[int, ...]:
        """One re-grouping per unit: ``(U,)``."""
        return (self.units,)

    def current_actions(self, state: SceneState) -> jax.Array:
        scene = state.scene
        return SC.unit_actions(scene.partner, scene.units)

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[Observation, SceneState]:
        c = self.config
        scene, real = SC.empty_scene(c.scene_characters, c.space, self.capacity, c.spacing)
        k_pick, k_place = jax.random.split(key)
        yaw, origin = SC.placement_frames(c.scene_characters, self.capacity, c.spacing, "random", k_place)
        pick = jax.random.randint(k_pick, (self.capacity // 2,), 0, params.bank.shape[0])
        placed = jax.vmap(SC.place_window)(params.bank[pick], yaw, origin)  # [P, 2, W, 262]
        window = placed.reshape((self.capacity,) + placed.shape[2:]) * jnp.asarray(real)[:, None, None]
        scene = scene._replace(window=window, observed=scene.real,  # fillers stay unplaced (zero)
                               memory=SC.fresh_memory(scene.partner, c.novelty_window))
        scene = scene._replace(units=SC.scene_units(scene, c.met_penalty_m))
        return scene_observations(scene, c.episode_clips, c.actions, c.reach_m), SceneState(scene, jnp.float32(0.0))

    def step_env(self, key: jax.Array, state: SceneState, actions: jax.Array, params: EnvParams):
        """Every unit's next clip under ``actions [U]``. -> (obs ``[U]``-leading, state, reward
        ``[U]``, done ``[]``, info)."""
        c, space = self.config, self.config.space
        actions = jnp.asarray(actions, jnp.int32)
        chex.assert_shape(actions, self.action_shape)
        scene = state.scene
        actions = SC.within_reach(scene, actions, c.reach_m)  # a unit out of reach keeps its grouping
        recent = SC.unit_recent(scene)  # [U, K]
        before = self.current_actions(state)
        new, _, raw = SC.scene_clip(params.net, key, scene, actions, space)
        # The reward sees each unit's seam as the model made it: its history, then its raw frames.
        made = jnp.concatenate([scene.window[:, -space.observed:], raw], axis=1)  # [C, W, 262]
        real = scene.real[scene.units]  # [U, 4]
        novel = (jax.vmap(new_partner)(scene.units, scene.memory[scene.units], actions, real)
                 if c.novelty == "partners" else None)
        earned = jax.vmap(tenure_share, in_axes=(0, None, 0))(tenure(scene.memory)[scene.units], c.div_tenure, real)
        r, parts = jax.vmap(reward, in_axes=(0, None, 0, 0, None, None, 0, 0 if novel is not None else None, 0))(
            made[scene.units], space.observed, recent, actions, params.smooth_sigma2, c.div_weight, real, novel,
            earned)
        # The units the next actions apply to, as rollout forms them.
        new = SC.reform_units(new, met_penalty_m=c.met_penalty_m)
        done = new.clip >= c.episode_clips
        stepped = SceneState(new, state.episode_return + jnp.mean(r))
        info = {"r_smooth": jnp.mean(parts["r_smooth"]), "r_div": jnp.mean(parts["r_div"]),
                "seam_jerk": parts["seam_jerk"], "episode_return": stepped.episode_return,
                "transitions": G.transitions(before, actions), "actions": actions}  # as carried out
        return scene_observations(new, c.episode_clips, c.actions, c.reach_m), stepped, r, done, info


def data_seam_sigma2(windows: jax.Array, seam: int) -> float:
    """The data's mean of ``D`` at frame ``seam`` of real windows ``[N, 2, F, 262]`` (canonical
    or world: D is frame free) — the scale of a real seam, for comparison with sigma^2."""
    pos = rep.features_to_positions(jnp.asarray(windows))
    return float(jnp.mean(seam_jerk_energy(pos, seam)))


def generate_bank(net: Net, key: jax.Array, size: int, config: SpaceConfig) -> jax.Array:
    """``size`` two-person windows drawn with nothing observed (and no guidance), canonical,
    de-normalised: the first clips that ``reset`` places. -> ``[size, 2, W, 262]``."""
    w = config.window
    zeros = jnp.zeros((2, w, rep.FEATURE_DIM), jnp.float32)
    mask = jnp.zeros((2, w, 1), jnp.float32)

    @jax.jit
    def draw(net, keys):
        x0 = jax.vmap(lambda k: smp.sample(net.denoise, k, zeros, mask, config.first_clip_sampler, net.motion_type,
                                           schedule=net.schedule, null_motion_type=net.null_type, stats=net.stats))(keys)
        return rep.denormalize(x0, net.stats)

    return draw(net, jax.random.split(key, size))


def calibrate_smooth_sigma2(env: InteractionEnv, params: EnvParams, key: jax.Array, episodes: int = 32) -> float:
    """``sigma^2`` of r_smooth from the model itself: the median seam energy ``D`` of a clip
    after a uniformly random re-grouping (over all 10, whatever the planner's action set, so that
    returns under every action set are on one scale), over ``episodes`` reset scenes (every unit
    of them, in a :class:`SceneEnv`).

    Scaled to the model's own re-groupings, a typical re-grouping scores ``exp(-1)``, a smoother
    one more and a rougher one less, which is the comparison the planner has to make. (Scaled to
    plain continuations, as first done, every re-grouping scored about 0 once the seams were
    blended — keep-partner seams became smoother than the data's — and r_smooth stopped telling
    re-groupings apart; docs/DECISIONS.md.)
    """
    k_reset, k_act = jax.random.split(key)
    keys = jax.random.split(k_reset, episodes)
    _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    actions = jax.random.randint(k_act, (episodes,) + env.action_shape, 0, G.NUM_ACTIONS)
    _, _, _, _, info = step(keys, state, actions, params)
    return float(jnp.median(info["seam_jerk"]))


def make_params(env: InteractionEnv, net: Net, bank_key: jax.Array, calibration_key: jax.Array) -> EnvParams:
    """The environment's parameters for ``net``: the first-clip bank (``bank_size`` windows drawn
    with ``bank_key``) and sigma^2 calibrated on random re-groupings (``calibration_key``)."""
    bank = generate_bank(net, bank_key, env.config.bank_size, env.config.space)
    params = EnvParams(net=net, bank=bank, smooth_sigma2=jnp.float32(1.0))
    sigma2 = calibrate_smooth_sigma2(env, params, calibration_key)
    return params.replace(smooth_sigma2=jnp.float32(sigma2))
