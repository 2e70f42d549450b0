"""The coordinatable interaction space: guided, inpainted generation of a unit's groups (docs/METHOD.md §4).

Per clip, each group ``(a, b)`` of a four-character unit takes its members' last ``H``
observed frames (world features), expresses them in the group's canonical frame, and draws a
``W = H + w`` frame window with the two-character model: the observed frames are inpainted,
and classifier guidance ``J`` keeps a social distance to the characters already generated
(and smooths the observed -> generated seam). The ``w`` new frames go back to the world.

Two orders (``SpaceConfig.order``):

- ``"sequential"`` (the paper's, Gauss-Seidel): a ``lax.scan`` over the unit's group slots,
  each guided against the groups generated before it in this clip;
- ``"parallel"`` (Jacobi): all groups in one ``lax.scan`` over the denoising steps, each guided
  at every step against the other groups' current x0 estimates.

Everything is a pure function of ``(net, key, ...)``; ``net`` carries the parameters so that
they are arguments of compiled functions, not constants. Characters carry world features
``[H, 262]`` (positions and velocities in the world; local rotations and contacts are frame
free). *Virtual partners* (a single's partner) and *imaginary* characters (fillers of the last
unit of a scene) are generated unobserved and never appear as guidance targets or outputs.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, NamedTuple

import chex
import jax
import jax.numpy as jnp

from mcia import representation as rep
from mcia.data.skeleton import PELVIS
from mcia.diffusion import sampler as smp
from mcia.diffusion.net import Net
from mcia.interaction import groups as G
from mcia.interaction.guidance import GuidanceConfig, Targets, guidance_objective, hips_xz, preconditioner


@dataclasses.dataclass(frozen=True)
class SpaceConfig:
    """Static settings of the interaction space (changing one recompiles)."""

    observed: int = 10  # H: observed frames at the start of each window
    new: int = 30  # w: generated frames per clip (one second at 30 fps)
    order: Literal["sequential", "parallel"] = "sequential"  # the paper's group after group, or Jacobi
    sampler: smp.SamplerConfig = smp.SamplerConfig()
    guidance: GuidanceConfig = GuidanceConfig()
    # Frames over which a clip's generated frames are blended onto its observed ones (0 = off;
    # sampler.align_to_observed). Off: decoded from their velocities (SamplerConfig.decode), clips
    # continue their prefix; blending hid the position channel's 0.1 m seam jump (docs/DECISIONS.md).
    seam_blend: int = 0

    def __post_init__(self):
        if self.order not in ("sequential", "parallel"):
            raise ValueError(f"SpaceConfig.order must be 'sequential' or 'parallel', got {self.order!r}")
        if self.observed < 1 or self.new < 1:
            raise ValueError(f"SpaceConfig: observed and new frames must be >= 1, got {self.observed}, {self.new}")
        if self.seam_blend < 0:
            raise ValueError(f"SpaceConfig: seam_blend must be >= 0 frames, got {self.seam_blend}")

    @property
    def window(self) -> int:
        return self.observed + self.new


# --------------------------------------------------------------------------- geometry


def group_frame(history: jax.Array) -> rep.CanonicalFrame:
    """Canonical frame of a group from its members' observed world features ``[2, H, 262]``
    (A's pelvis and facing at the first observed frame, docs/METHOD.md §2)."""
    return rep.canonical_frame(rep.features_to_positions(history))


def observed_window(history: jax.Array, real: jax.Array, frame: rep.CanonicalFrame, net: Net,
                    window: int) -> tuple[jax.Array, jax.Array]:
    """The normalised, canonical observed window and its mask.

    history ``[2, H, 262]`` world; real ``[2]`` (0 for a virtual partner / imaginary character:
    none of its frames are observed). -> observed ``[2, W, 262]``, mask ``[2, W, 1]``.
    """
    h = history.shape[1]
    canon = rep.normalize(rep.transform_features(history, frame), net.stats)
    observed = jnp.zeros((2, window, rep.FEATURE_DIM), jnp.float32).at[:, :h].set(canon)
    frames = (jnp.arange(window) < h).astype(jnp.float32)
    mask = real.astype(jnp.float32)[:, None, None] * frames[None, :, None]
    return observed, mask


def _to_world(x0: jax.Array, frame: rep.CanonicalFrame, net: Net) -> jax.Array:
    """Normalised canonical ``[2, W, 262]`` -> world features."""
    return rep.features_to_world(rep.denormalize(x0, net.stats), frame)


def generate_group(net: Net, key: jax.Array, history: jax.Array, real: jax.Array, frame: rep.CanonicalFrame,
                   targets: Targets, config: SpaceConfig, observed_members: jax.Array | None = None) -> smp.Denoised:
    """One group's window, in the world (the paper's Algorithm 1 for one group).

    history ``[2, H, 262]`` world features; real ``[2]`` (0: virtual partner or imaginary);
    observed_members ``[2]`` (default ``real``): whose history is inpainted (a scene's first clip
    observes no one); frame: the group's canonical frame; targets: other characters' hips.
    -> :class:`~mcia.diffusion.sampler.Denoised` of ``[2, W, 262]`` world features whose first H
    frames are the observed ones (``raw``: before seam blending).
    """
    chex.assert_shape(history, (2, config.observed, rep.FEATURE_DIM))
    observed_members = real if observed_members is None else observed_members * real
    observed, mask = observed_window(history, observed_members, frame, net, config.window)
    g = config.guidance
    guidance_fn = None
    if g.active:
        guidance_fn = lambda x0: guidance_objective(x0, frame, real, targets, net.stats, config.observed, g)  # noqa: E731
    out = smp.sample(net.denoise, key, observed, mask, config.sampler, net.motion_type, guidance_fn=guidance_fn,
                     schedule=net.schedule, null_motion_type=net.null_type,
                     guidance_precondition=preconditioner(net.stats, config.observed, g),
                     guidance_scale=g.guidance_scale, align_blend=config.seam_blend, stats=net.stats, return_raw=True)
    return smp.Denoised(_to_world(out.x0, frame, net), _to_world(out.raw, frame, net))


# --------------------------------------------------------------------------- a unit's clip


class UnitClip(NamedTuple):
    windows: jax.Array  # [4, W, 262] each character's window, world features
    slot_windows: jax.Array  # [MAX_GROUPS, 2, W, 262] per group slot (virtual partners included)
    raw_windows: jax.Array  # [4, W, 262] the same before seam blending (as the model made them)


class Slots(NamedTuple):
    """Per group slot of a unit under one re-grouping (leading axis ``[MAX_GROUPS]``)."""

    keys: jax.Array  # [S] PRNG keys
    members: jax.Array  # [S, 2] unit-local characters (VIRTUAL/UNUSED < 0)
    history: jax.Array  # [S, 2, H, 262] world features
    real: jax.Array  # [S, 2] 1 for real members
    observe: jax.Array  # [S, 2] 1 for members whose history is inpainted
    valid: jax.Array  # [S] 1 for slots holding a group
    frames: rep.CanonicalFrame  # [S] canonical frames


def _slot_inputs(history: jax.Array, real: jax.Array, action: jax.Array):
    """Members, histories and realness of each group slot under ``action``.

    history ``[4, H, 262]``; real ``[4]`` (0 for imaginary characters). -> members ``[S, 2]``,
    hist ``[S, 2, H, 262]``, member_real ``[S, 2]``, valid ``[S]``.
    """
    members = jnp.asarray(G.REGROUPINGS)[action]  # [S, 2] with VIRTUAL/UNUSED < 0
    valid = jnp.asarray(G.SLOT_VALID)[action]
    safe = jnp.maximum(members, 0)
    # A virtual partner's history is a copy of its single (never observed, mask 0).
    safe = safe.at[:, 1].set(jnp.where(members[:, 1] >= 0, safe[:, 1], safe[:, 0]))
    hist = history[safe]  # [S, 2, H, 262]
    member_real = (members >= 0) * real[safe]
    return members, hist, member_real.astype(jnp.float32), valid


def _slot_frames(hist: jax.Array, member_real: jax.Array) -> rep.CanonicalFrame:
    """Group frames ``[S]``; a slot whose A is imaginary but B is real is framed on B."""
    frames = jax.vmap(group_frame)(hist)
    flipped = jax.vmap(group_frame)(jnp.flip(hist, axis=1))
    use_b = (member_real[:, 0] == 0) & (member_real[:, 1] > 0)
    return rep.CanonicalFrame(jnp.where(use_b, flipped.yaw, frames.yaw),
                              jnp.where(use_b[:, None], flipped.origin, frames.origin))


def _scatter_to_characters(slot_windows: jax.Array, action: jax.Array) -> jax.Array:
    """``[S, 2, W, 262]`` -> each character's window ``[4, W, 262]``."""
    slot = jnp.asarray(G.SLOT_OF)[action]
    side = jnp.asarray(G.SIDE_OF)[action]
    return slot_windows[slot, side]


def unit_clip(net: Net, key: jax.Array, history: jax.Array, real: jax.Array, action: jax.Array,
              external: Targets, config: SpaceConfig, frames: rep.CanonicalFrame | None = None,
              observe: jax.Array | None = None) -> UnitClip:
    """The next clip of a four-character unit under re-grouping ``action``.

    history ``[4, H, 262]`` world features; real ``[4]`` (imaginary fillers 0); action int;
    external: hips of characters outside the unit ``[K, W, 2]``; frames: optional per-slot
    canonical frames (the first clip of a scene places its groups; default: from the history);
    observe: ``[4]`` whose history is inpainted (0 for a character's first clip; default all).
    """
    chex.assert_shape(history, (G.NUM_CHARACTERS, config.observed, rep.FEATURE_DIM))
    members, hist, member_real, valid = _slot_inputs(history, real, action)
    observe = jnp.ones((G.NUM_CHARACTERS,), jnp.float32) if observe is None else jnp.asarray(observe, jnp.float32)
    _, _, member_observed, _ = _slot_inputs(history, observe, action)
    if frames is None:
        frames = _slot_frames(hist, member_real)
    slots = Slots(jax.random.split(key, G.MAX_GROUPS), members, hist, member_real, member_observed, valid, frames)
    generate = _sequential if config.order == "sequential" else _parallel
    out = generate(net, slots, external, config)
    chex.assert_shape(out.x0, (G.MAX_GROUPS, 2, config.window, rep.FEATURE_DIM))
    return UnitClip(_scatter_to_characters(out.x0, action), out.x0, _scatter_to_characters(out.raw, action))


def _unit_targets(generated_hips: jax.Array, generated: jax.Array, members: jax.Array,
                  external: Targets) -> Targets:
    """Targets for one group: the unit's characters already generated (not the group's own
    members), then the external ones. generated_hips ``[4, W, 2]``, generated ``[4]``."""
    own = (jnp.arange(G.NUM_CHARACTERS)[:, None] == members[None, :]).any(axis=1)
    valid = generated * (1.0 - own)
    return Targets(jnp.concatenate([generated_hips, external.hips]),
                   jnp.concatenate([valid, external.valid]))


def _sequential(net: Net, slots: Slots, external: Targets, config: SpaceConfig) -> smp.Denoised:
    """The paper's order: group after group, each guided against the groups generated before
    it in this clip (Gauss-Seidel). -> per-slot world windows ``[S, 2, W, 262]``."""
    w = config.window

    def body(carry, slot: Slots):
        gen_hips, generated = carry
        targets = _unit_targets(gen_hips, generated, slot.members, external)

        def run(_):
            return generate_group(net, slot.keys, slot.history, slot.real, slot.frames, targets, config,
                                  observed_members=slot.observe)

        empty = jnp.zeros((2, w, rep.FEATURE_DIM), jnp.float32)
        out = jax.lax.cond(slot.valid, run, lambda _: smp.Denoised(empty, empty), None)
        hips = hips_xz(out.x0)  # [2, W, 2]
        # Record the real members as generated targets for the next groups.
        for k in range(2):
            c = slot.members[k]
            is_target = (c >= 0) & slot.valid & (slot.real[k] > 0)
            cc = jnp.maximum(c, 0)
            gen_hips = gen_hips.at[cc].set(jnp.where(is_target, hips[k], gen_hips[cc]))
            generated = generated.at[cc].set(jnp.where(is_target, 1.0, generated[cc]))
        return (gen_hips, generated), out

    init = (jnp.zeros((G.NUM_CHARACTERS, w, 2), jnp.float32), jnp.zeros((G.NUM_CHARACTERS,), jnp.float32))
    _, out = jax.lax.scan(body, init, slots)
    return out


def _parallel(net: Net, slots: Slots, external: Targets, config: SpaceConfig) -> smp.Denoised:
    """All groups together (Jacobi): one scan over the DDIM steps with the network batched over
    the groups, each group guided at every step against the others' current x0."""
    s_count = G.MAX_GROUPS
    w = config.window
    frames = slots.frames
    observed, mask = jax.vmap(lambda h, r, f: observed_window(h, r, f, net, w))(
        slots.history, slots.real * slots.observe, frames)  # [S, 2, W, 262], [S, 2, W, 1]
    mask = jnp.broadcast_to(mask, observed.shape)
    g = config.guidance
    real_flat = (slots.real * slots.valid[:, None]).reshape(-1)
    chars_flat = jnp.where(slots.members >= 0, slots.members, -1).reshape(-1)  # whose hips each row is
    precondition = preconditioner(net.stats, config.observed, g)

    def guide_all(x0):
        world = jax.vmap(lambda x, f: rep.to_world(rep.features_to_positions(rep.denormalize(x, net.stats)), f))(
            jax.lax.stop_gradient(x0), frames)  # [S, 2, W, 22, 3]
        hips = world[:, :, :, PELVIS][..., jnp.array([0, 2])].reshape(s_count * 2, w, 2)

        def one(x, mem, real, frame, m):
            own = (chars_flat[:, None] == mem[None, :]).any(axis=1) & (chars_flat >= 0)
            targets = Targets(jnp.concatenate([hips, external.hips]),
                              jnp.concatenate([real_flat * (1.0 - own), external.valid]))
            objective = lambda z: guidance_objective(z, frame, real, targets, net.stats, config.observed, g)  # noqa: E731
            return smp.guide(x, objective, g.guidance_scale, m, precondition)

        return jax.vmap(one)(x0, slots.members, slots.real, frames, mask)

    types = jnp.full((s_count,), net.motion_type, jnp.int32)
    out = smp.denoise_loop(net.denoise, net.schedule, config.sampler, slots.keys[0], observed, mask, types,
                           net.null_type, guide_all if g.active else None,
                           smp.seam_aligner(observed, mask, net.stats, config.seam_blend) if config.seam_blend else None,
                           stats=net.stats)
    valid = slots.valid[:, None, None, None]
    to_world = jax.vmap(lambda x, f: _to_world(x, f, net))
    return smp.Denoised(to_world(out.x0, frames) * valid, to_world(out.raw, frames) * valid)
