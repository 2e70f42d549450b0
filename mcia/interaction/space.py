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
from mcia import sharding
from mcia.data.skeleton import PELVIS
from mcia.diffusion import pretrained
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
    # How a scene's groups are laid out for the network (sequential order): "slots" generates all
    # four group slots of every unit (an unused slot's work is thrown away); "packed" only the real
    # groups, U at a time (units_clip). The same clips wherever no unit has four groups.
    layout: Literal["slots", "packed"] = "packed"
    # 5 steps (DPM-Solver++(2M), SamplerConfig.solver): 5.5x the paper configuration's environment
    # rate; at N = 16 against it (16 seeds) no statistic worse: TS, close share, FID_k, FID_g (+0.36
    # [-0.03, +0.72]) and FID_i level, contact and foot skating better; 4 steps left FID_g worse
    # (+0.51 [+0.13, +0.89]) (docs/DECISIONS.md)
    sampler: smp.SamplerConfig = smp.SamplerConfig(num_steps=5)
    guidance: GuidanceConfig = GuidanceConfig()
    # Frames over which a clip's generated frames are blended onto its observed ones (0 = off;
    # sampler.align_to_observed). Off: decoded from their velocities (SamplerConfig.decode), clips
    # continue their prefix; blending hid the position channel's 0.1 m seam jump (docs/DECISIONS.md).
    seam_blend: int = 0
    # DDIM steps of a scene's first clip, drawn with nothing observed (scene.start_scene and the
    # environment's first-clip bank), where few steps lose most pose detail; 0 = sampler.num_steps.
    # 20 (then 4 a clip) halved the scenes' FID_g excess at N = 16 and levelled the close share
    # against the paper's configuration, for one 20-step clip per scene (docs/DECISIONS.md)
    first_clip_steps: int = 20

    def __post_init__(self):
        if self.order not in ("sequential", "parallel"):
            raise ValueError(f"SpaceConfig.order must be 'sequential' or 'parallel', got {self.order!r}")
        if self.layout not in ("slots", "packed"):
            raise ValueError(f"SpaceConfig.layout must be 'slots' or 'packed', got {self.layout!r}")
        if self.observed < 1 or self.new < 1:
            raise ValueError(f"SpaceConfig: observed and new frames must be >= 1, got {self.observed}, {self.new}")
        if self.seam_blend < 0:
            raise ValueError(f"SpaceConfig: seam_blend must be >= 0 frames, got {self.seam_blend}")
        if self.first_clip_steps < 0:
            raise ValueError(f"SpaceConfig: first_clip_steps must be >= 0 (0: the sampler's), got {self.first_clip_steps}")

    @property
    def window(self) -> int:
        return self.observed + self.new

    @property
    def steps_label(self) -> str:
        """The step counts and solver for a table's notes: "5 DPM-Solver++(2M) steps (a scene's first
        clip 20)"."""
        first = self.first_clip_sampler.num_steps
        steps = f"{self.sampler.num_steps} {smp.SOLVER_LABELS[self.sampler.resolved().solver]} steps"
        return steps + (f" (a scene's first clip {first})" if first != self.sampler.num_steps else "")

    @property
    def first_clip_sampler(self) -> smp.SamplerConfig:
        """The sampler of a scene's first clip (``first_clip_steps``, else the clips' own)."""
        if not self.first_clip_steps:
            return self.sampler
        return dataclasses.replace(self.sampler, num_steps=self.first_clip_steps)


def for_model(model: pretrained.TwoCharacterModel, space: SpaceConfig, where: str = "model") -> SpaceConfig:
    """``space`` as ``model`` is sampled with: its solver resolved (``pretrained.resolve_sampler``:
    "auto" becomes the model's recommended one), after warning where a distilled student would
    be sampled off its grid (:func:`warn_student_grid`)."""
    resolved = dataclasses.replace(space, sampler=pretrained.resolve_sampler(model, space.sampler))
    warn_student_grid(model, resolved, where)
    return resolved


def warn_student_grid(model: pretrained.TwoCharacterModel, space: SpaceConfig, where: str = "model") -> bool:
    """Warn (True) where a distilled student would sample a scene's clips or its first clip on
    another grid than it was distilled for (``pretrained.warn_step_mismatch``)."""
    clips = pretrained.warn_step_mismatch(model, space.sampler, where, "its clips sampled")
    first = space.first_clip_sampler != space.sampler and pretrained.warn_step_mismatch(
        model, space.first_clip_sampler, where, "a scene's first clip sampled",
        f"--first-clip-steps {pretrained.distilled_steps(model)}")
    return bool(clips or first)


# The paper's configuration (groups one after another, every group slot computed, InterGen's
# sampler cut to 20 DDIM steps): what benchmarks.env and evaluate's --versus-paper compare with.
PAPER_SPACE = SpaceConfig(order="sequential", layout="slots", sampler=smp.SamplerConfig(num_steps=20, solver="ddim"))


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


def unit_slots(key: jax.Array, history: jax.Array, real: jax.Array, action: jax.Array,
               frames: rep.CanonicalFrame | None = None, observe: jax.Array | None = None) -> Slots:
    """A unit's group slots under re-grouping ``action`` (see :func:`unit_clip` for the arguments)."""
    members, hist, member_real, valid = _slot_inputs(history, real, action)
    observe = jnp.ones((G.NUM_CHARACTERS,), jnp.float32) if observe is None else jnp.asarray(observe, jnp.float32)
    _, _, member_observed, _ = _slot_inputs(history, observe, action)
    if frames is None:
        frames = _slot_frames(hist, member_real)
    return Slots(jax.random.split(key, G.MAX_GROUPS), members, hist, member_real, member_observed, valid, frames)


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
    add = lambda x: None if x is None else jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], x)  # noqa: E731
    clip = units_clip(net, key[None], history[None], jnp.asarray(real)[None], jnp.asarray(action)[None],
                      add(external), config, add(frames), add(observe))
    return jax.tree_util.tree_map(lambda a: a[0], clip)


def units_clip(net: Net, keys: jax.Array, history: jax.Array, real: jax.Array, actions: jax.Array,
               external: Targets, config: SpaceConfig, frames: rep.CanonicalFrame | None = None,
               observe: jax.Array | None = None, mesh=None) -> UnitClip:
    """The next clip of ``U`` units at once: :func:`unit_clip` with a leading unit axis on every
    argument (keys ``[U]``, history ``[U, 4, H, 262]``, real ``[U, 4]``, actions ``[U]``, external
    ``[U, K, W, 2]`` / ``[U, K]``, frames ``[U, 4]``, observe ``[U, 4]``) and on the result.

    The groups are laid out by ``config.layout`` (sequential order): "slots" runs every unit's four
    slots under ``vmap``; "packed" generates only the real groups, ``U`` at a time
    (:func:`_packed`). The parallel order always generates all slots together. mesh: optional
    device mesh over which each packed chunk's windows are split (``sharding.constrain_batch``).
    """
    u = history.shape[0]
    chex.assert_shape(history, (u, G.NUM_CHARACTERS, config.observed, rep.FEATURE_DIM))
    chex.assert_shape(actions, (u,))
    observe = jnp.ones((u, G.NUM_CHARACTERS), jnp.float32) if observe is None else observe
    if frames is None:
        slots = jax.vmap(lambda k, h, r, a, o: unit_slots(k, h, r, a, observe=o))(keys, history, real, actions, observe)
    else:
        slots = jax.vmap(unit_slots)(keys, history, real, actions, frames, observe)
    if config.order == "sequential" and config.layout == "packed":
        out = _packed(net, slots, external, config, mesh)
    else:
        generate = _sequential if config.order == "sequential" else _parallel
        out = jax.vmap(lambda sl, ext: generate(net, sl, ext, config))(slots, external)
    chex.assert_shape(out.x0, (u, G.MAX_GROUPS, 2, config.window, rep.FEATURE_DIM))
    scatter = jax.vmap(_scatter_to_characters)
    return UnitClip(scatter(out.x0, actions), out.x0, scatter(out.raw, actions))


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


def _packed(net: Net, slots: Slots, external: Targets, config: SpaceConfig, mesh=None) -> smp.Denoised:
    """The sequential order over only the real groups of ``U`` units (``config.layout = "packed"``).

    A unit's k-th group is generated after its (k-1)-th, guided against the ones before it, as in
    :func:`_sequential`; across units the groups are independent given the last clip. So the real
    groups, ordered by (k, unit), are generated in chunks of ``U`` windows (one network batch per
    DDIM step): a ``lax.while_loop`` runs ``ceil(groups / U)`` chunks instead of four slot steps.
    A unit with four groups can have two of them in one chunk (its 3rd and 4th, when fewer than
    ``U`` units have three or more): those two are guided against each other's current x0 at
    every step, the Jacobi coupling of :func:`_parallel`. Otherwise every group sees exactly what
    :func:`_sequential` shows it, and draws the same noise (its slot key).

    slots: leading ``[U, S]``; external: hips ``[U, K, W, 2]``, valid ``[U, K]``. -> per-slot world
    windows ``[U, S, 2, W, 262]`` (zeros in unused slots).
    """
    u, s_count = slots.valid.shape
    w = config.window
    g = config.guidance
    flat = jax.tree_util.tree_map(lambda a: a.reshape((u * s_count,) + a.shape[2:]), slots)
    unit_of = jnp.repeat(jnp.arange(u), s_count)  # [U S]
    rank = jnp.where(slots.valid, jnp.arange(s_count)[None, :] * u + jnp.arange(u)[:, None], u * s_count)
    order = jnp.argsort(rank.reshape(-1))  # flat slot ids, the real groups first by (k, unit)
    count = jnp.sum(slots.valid.astype(jnp.int32))
    precondition = preconditioner(net.stats, config.observed, g)
    types = jnp.full((u,), net.motion_type, jnp.int32)

    def chunk(j, carry):
        x0_all, raw_all, gen_hips, generated = carry
        rows = jax.lax.dynamic_slice(order, (j * u,), (u,))
        row_valid = (j * u + jnp.arange(u)) < count
        sl = jax.tree_util.tree_map(lambda a: a[rows], flat)
        units = unit_of[rows]
        observed, mask = jax.vmap(lambda h, r, f: observed_window(h, r, f, net, w))(
            sl.history, sl.real * sl.observe, sl.frames)
        mask = jnp.broadcast_to(mask, observed.shape)
        sl, observed, mask = sharding.constrain_batch((sl, observed, mask), mesh)  # the chunk's windows
        # Targets of row r: its unit's characters generated in earlier chunks, its unit's groups
        # in this chunk (their current x0), then the characters outside its unit.
        in_chunk = (units[:, None] == units[None, :]) & ~jnp.eye(u, dtype=bool) & row_valid[None, :]  # [U, U]
        chunk_real = jnp.where(in_chunk[:, :, None], sl.real[None, :, :] * sl.valid[None, :, None], 0.0)  # [U, U, 2]
        own = (jnp.arange(G.NUM_CHARACTERS)[None, :, None] == sl.members[:, None, :]).any(axis=-1)  # [U, 4]
        earlier = Targets(gen_hips[units], generated[units] * (1.0 - own))
        ext = Targets(external.hips[units], external.valid[units])

        def guide_all(x0):
            world = jax.vmap(lambda x, f: rep.to_world(rep.features_to_positions(rep.denormalize(x, net.stats)), f))(
                jax.lax.stop_gradient(x0), sl.frames)  # [U, 2, W, 22, 3]
            hips = world[:, :, :, PELVIS][..., jnp.array([0, 2])].reshape(u * 2, w, 2)

            def one(x, real, frame, m, e_hips, e_valid, c_valid, x_ext_hips, x_ext_valid):
                targets = Targets(jnp.concatenate([e_hips, hips, x_ext_hips]),
                                  jnp.concatenate([e_valid, c_valid.reshape(-1), x_ext_valid]))
                objective = lambda z: guidance_objective(z, frame, real, targets, net.stats, config.observed, g)  # noqa: E731
                return smp.guide(x, objective, g.guidance_scale, m, precondition)

            return jax.vmap(one)(x0, sl.real, sl.frames, mask, earlier.hips, earlier.valid, chunk_real,
                                 ext.hips, ext.valid)

        align = smp.seam_aligner(observed, mask, net.stats, config.seam_blend) if config.seam_blend else None
        out = smp.denoise_loop(net.denoise, net.schedule, config.sampler, sl.keys, observed, mask, types,
                               net.null_type, guide_all if g.active else None, align, stats=net.stats)
        to_world = jax.vmap(lambda x, f: _to_world(x, f, net))
        x0, raw = to_world(out.x0, sl.frames), to_world(out.raw, sl.frames)
        write = jnp.where(row_valid, rows, u * s_count)  # rows past the real groups are dropped
        x0_all = x0_all.at[write].set(x0, mode="drop")
        raw_all = raw_all.at[write].set(raw, mode="drop")
        # The real members become targets of their unit's later groups.
        hips = hips_xz(x0)  # [U, 2, W, 2]
        for k in range(2):
            c = sl.members[:, k]
            is_target = row_valid & (c >= 0) & (sl.real[:, k] > 0)
            at_unit = jnp.where(is_target, units, u)
            gen_hips = gen_hips.at[at_unit, jnp.maximum(c, 0)].set(hips[:, k], mode="drop")
            generated = generated.at[at_unit, jnp.maximum(c, 0)].set(1.0, mode="drop")
        return x0_all, raw_all, gen_hips, generated

    zeros = jnp.zeros((u * s_count, 2, w, rep.FEATURE_DIM), jnp.float32)
    init = (zeros, zeros, jnp.zeros((u, G.NUM_CHARACTERS, w, 2), jnp.float32),
            jnp.zeros((u, G.NUM_CHARACTERS), jnp.float32))
    chunks = (count + u - 1) // u
    _, carry = jax.lax.while_loop(lambda c: c[0] < chunks, lambda c: (c[0] + 1, chunk(c[0], c[1])), (0, init))
    x0_all, raw_all = carry[0], carry[1]
    shape = (u, s_count, 2, w, rep.FEATURE_DIM)
    return smp.Denoised(x0_all.reshape(shape), raw_all.reshape(shape))
