"""Transition planning as an MDP (SPEC §5), gymnax style: ``reset`` and ``step`` are pure
functions of ``(key, state, action, params)`` over pytree state, with auto-reset.

One environment is one four-character planning unit. ``reset`` places two pairs in the world:
their first clips come from a bank of windows the model generated with nothing observed
(drawn once, ahead of training, so that the auto-reset inside ``step`` costs a gather rather
than a second generation), each placed at a random position and heading. ``step`` generates the
unit's next clip under the chosen re-grouping with the interaction space.

Reward ``r = r_smooth + r_div``:

- ``r_smooth = exp(-D / sigma^2)`` with ``D`` the mean over the unit's characters, joints and
  the ten frames around the seam (five each side) of ``|acc[f+1] - acc[f]|^2``, acceleration in
  m/s^2; ``sigma^2`` is the data's mean of ``D`` over the same frames (recorded in
  ``EnvParams``), so typical mocap smoothness scores ``exp(-1)``.
- ``r_div = 1`` when the chosen re-grouping is not among the ``novelty_window`` previous
  groupings of the episode (the initial one included), else 0.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mcia import representation as rep
from mcia.data.skeleton import PELVIS
from mcia.interaction import groups as G
from mcia.interaction.space import Net, SpaceConfig, Targets, unit_clip

FPS = 30.0
SEAM_HALF = 5  # frames each side of the seam in r_smooth ("ten frames at the transition")


@struct.dataclass
class EnvParams:
    """Arrays the environment reads (a pytree: an argument of compiled functions)."""

    net: Net
    bank: jax.Array  # [B, 2, W, 262] canonical first-clip windows (generated unobserved)
    smooth_sigma2: jax.Array  # data's mean seam jerk energy D
    pair_distance: jax.Array  # metres between the two pairs' origins at reset
    episode_clips: int = struct.field(pytree_node=False, default=8)
    novelty_window: int = struct.field(pytree_node=False, default=3)
    matchings_only: bool = struct.field(pytree_node=False, default=False)


class EnvState(NamedTuple):
    window: jax.Array  # [4, W, 262] world features of the last clip
    action: jax.Array  # int: the current grouping
    recent: jax.Array  # [K] previous groupings, most recent first (-1 = none yet)
    t: jax.Array  # clips generated in this episode (after the first)
    episode_return: jax.Array


class Observation(NamedTuple):
    """The unit's last clip in the unit's own frame (translation and rotation free)."""

    characters: jax.Array  # [4, D] per-character features
    partner: jax.Array  # [4, 4] 1 where two characters are partners now
    recent: jax.Array  # [10] how often each re-grouping was used in the novelty window
    progress: jax.Array  # [] t / episode_clips


OBS_POSE_FRAMES = (-1, -6)  # frames of the last clip whose poses the observation carries
CHARACTER_FEATURES = 2 + 2 + 2 + 66 * len(OBS_POSE_FRAMES)


def seam_jerk_energy(positions: jax.Array, seam: int, half: int = SEAM_HALF) -> jax.Array:
    """``D``: mean ``|acc[f+1] - acc[f]|^2`` (m/s^2) over joints and frames ``seam - half ..
    seam + half``. positions ``[..., F, 22, 3]`` -> ``[...]``."""
    acc = (positions[..., 2:, :, :] - 2 * positions[..., 1:-1, :, :] + positions[..., :-2, :, :]) * FPS**2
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


def observe(state: EnvState, episode_clips: int) -> Observation:
    """The unit's observation; ``episode_clips`` scales the progress feature."""
    pos = rep.features_to_positions(state.window)  # [4, W, 22, 3]
    frame = unit_frame(pos[:, -1])
    local = rep.to_canonical(pos, frame)
    pelvis = local[:, -1, PELVIS, jnp.array([0, 2])]
    facing = rep.facing_direction(local[:, -1])[:, jnp.array([0, 2])]
    velocity = (local[:, -1, PELVIS] - local[:, -6, PELVIS])[:, jnp.array([0, 2])] * (FPS / 5.0)
    poses = [(local[:, f] - local[:, f, PELVIS:PELVIS + 1] * jnp.array([1.0, 0.0, 1.0])).reshape(4, -1)
             for f in OBS_POSE_FRAMES]
    characters = jnp.concatenate([pelvis, facing, velocity] + poses, axis=-1)
    p = jnp.asarray(G.PARTNER)[state.action]
    partner = (p[:, None] == jnp.arange(4)[None, :]).astype(jnp.float32)
    valid = state.recent >= 0
    recent = jnp.sum((state.recent[:, None] == jnp.arange(G.NUM_ACTIONS)[None]) * valid[:, None], axis=0)
    return Observation(characters, partner, recent.astype(jnp.float32),
                       state.t.astype(jnp.float32) / episode_clips)


def place_first_clip(key: jax.Array, params: EnvParams) -> jax.Array:
    """Two bank windows placed in the world: pair 0 at the origin, pair 1 ``pair_distance`` away
    in a random direction, each with a random heading. -> ``[4, W, 262]`` world features."""
    k_pick, k_yaw, k_dir = jax.random.split(key, 3)
    pick = jax.random.randint(k_pick, (2,), 0, params.bank.shape[0])
    yaw = jax.random.uniform(k_yaw, (2,), minval=-jnp.pi, maxval=jnp.pi)
    direction = jax.random.uniform(k_dir, (), minval=-jnp.pi, maxval=jnp.pi)
    offset = params.pair_distance * jnp.array([jnp.sin(direction), 0.0, jnp.cos(direction)])
    origins = jnp.stack([jnp.zeros(3), offset])
    windows = jax.vmap(lambda w, y, o: rep.features_to_world(w, rep.CanonicalFrame(y, o)))(
        params.bank[pick], yaw, origins)  # [2 pairs, 2, W, 262]
    return windows.reshape((4,) + windows.shape[2:])


class InteractionEnv:
    """The environment; holds only static things (the network's apply and the space config)."""

    def __init__(self, apply, config: SpaceConfig):
        self.apply = apply
        self.config = config

    @property
    def num_actions(self) -> int:
        return G.NUM_ACTIONS

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[Observation, EnvState]:
        window = place_first_clip(key, params)
        state = EnvState(window, jnp.int32(0), jnp.full((params.novelty_window,), -1, jnp.int32).at[0].set(0),
                         jnp.int32(0), jnp.float32(0.0))
        return observe(state, params.episode_clips), state

    def step(self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams):
        """-> (obs, state, reward, done, info); auto-resets when the episode ends."""
        k_clip, k_reset = jax.random.split(key)
        action = jnp.asarray(action, jnp.int32)
        if params.matchings_only:
            action = jnp.minimum(action, G.NUM_MATCHINGS - 1)
        history = state.window[:, -self.config.observed:]
        none = Targets(jnp.zeros((0, self.config.window, 2)), jnp.zeros((0,)))
        clip = unit_clip(self.apply, params.net, k_clip, history, jnp.ones(4), action, none, self.config)
        window = clip.windows
        seam = self.config.observed
        d = jnp.mean(seam_jerk_energy(rep.features_to_positions(window), seam))
        r_smooth = jnp.exp(-d / params.smooth_sigma2)
        r_div = (~(state.recent == action).any()).astype(jnp.float32)
        reward = r_smooth + r_div
        recent = jnp.concatenate([action[None], state.recent[:-1]])
        t = state.t + 1
        done = t >= params.episode_clips
        stepped = EnvState(window, action, recent, t, state.episode_return + reward)
        _, fresh = self.reset(k_reset, params)
        next_state = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), fresh, stepped)
        info = {"r_smooth": r_smooth, "r_div": r_div, "seam_jerk": d,
                "episode_return": stepped.episode_return, "transitions": G.transitions(state.action, action)}
        return observe(next_state, params.episode_clips), next_state, reward, done, info


def data_seam_sigma2(windows: np.ndarray, seam: int) -> float:
    """``sigma^2`` of r_smooth: the data's mean of ``D`` at frame ``seam`` of real windows
    ``[N, 2, F, 262]`` (canonical or world: D is frame free)."""
    pos = rep.features_to_positions(jnp.asarray(windows))
    return float(jnp.mean(seam_jerk_energy(pos, seam)))


def generate_bank(apply, net: Net, key: jax.Array, size: int, config: SpaceConfig) -> jax.Array:
    """``size`` two-person windows drawn with nothing observed (and no guidance), canonical,
    de-normalised: the first clips that ``reset`` places. -> ``[size, 2, W, 262]``."""
    from mcia.diffusion import sampler as smp

    w = config.window
    zeros = jnp.zeros((2, w, rep.FEATURE_DIM), jnp.float32)
    mask = jnp.zeros((2, w, 1), jnp.float32)
    denoise = lambda x, t, c: apply(net.params, x, t, c)  # noqa: E731

    @jax.jit
    def draw(keys):
        x0 = jax.vmap(lambda k: smp.sample(denoise, k, zeros, mask, config.sampler, net.motion_type,
                                           schedule=net.schedule, null_motion_type=net.null_type))(keys)
        return rep.denormalize(x0, net.stats)

    return draw(jax.random.split(key, size))


def calibrate_smooth_sigma2(env: InteractionEnv, params: EnvParams, key: jax.Array, episodes: int = 32) -> float:
    """``sigma^2`` of r_smooth from the model itself: the median seam energy ``D`` of a clip
    after a uniformly random re-grouping, over ``episodes`` reset scenes.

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
    n = G.NUM_MATCHINGS if params.matchings_only else G.NUM_ACTIONS
    actions = jax.random.randint(k_act, (episodes,), 0, n)
    _, _, _, _, info = step(keys, state, actions, params)
    return float(jnp.median(info["seam_jerk"]))
