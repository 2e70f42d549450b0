"""The coordinatable interaction space: guided, inpainted generation of a unit's groups (SPEC §4).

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
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mcia import representation as rep
from mcia.data.skeleton import PELVIS
from mcia.diffusion import sampler as smp
from mcia.diffusion.schedule import Schedule, cosine_schedule, ddim_step, ddim_timesteps
from mcia.interaction import groups as G


@dataclasses.dataclass(frozen=True)
class SpaceConfig:
    """Static settings of the interaction space (changing one recompiles)."""

    observed: int = 10  # H: observed frames at the start of each window
    new: int = 30  # w: generated frames per clip (one second at 30 fps)
    tau: float = 1.0  # social-distance threshold of J_hip, metres (proxemics' personal space)
    hip_weight: float = 1.0  # lambda_hip
    # lambda_acc (J_acc in (m/s^2)^2). Off by default since seam blending (seam_blend) makes the
    # seam continuous: at 3e-6 its per-joint gradient put a jerk a few frames after each seam
    # (TS 0.30 vs 0.13 without it, before the hip step was smoothed); see docs/DECISIONS.md.
    acc_weight: float = 0.0
    seam_frames: int = 5  # frames on each side of the seam that J_acc looks at
    guidance_scale: float = 10.0  # measured: non-partner closeness 7.9 % off, 1.5 % at 3, 0.15 % at 10
    guidance: bool = True  # False: no cross-group guidance at all (the independent baseline)
    order: str = "sequential"  # or "parallel"
    sampler: smp.SamplerConfig = smp.SamplerConfig()
    rigid_guidance: bool = True  # the hip gradient moves the whole body (see rigid_precondition)
    # Frames over which a clip's generated frames are blended onto its observed ones (0 = off;
    # SamplerConfig.seam_blend). The trained models reproduce an observed prefix only to ~0.2 m,
    # so without it every clip seam jumps (docs/DECISIONS.md).
    seam_blend: int = 30
    guidance_smooth: float = 4.0  # frames (Gaussian sigma) over which the rigid hip step is smoothed

    def __post_init__(self):
        if self.order not in ("sequential", "parallel"):
            raise ValueError(f"SpaceConfig.order must be 'sequential' or 'parallel', got {self.order!r}")
        if self.observed < 1 or self.new < 1:
            raise ValueError(f"SpaceConfig: observed and new frames must be >= 1, got {self.observed}, {self.new}")

    @property
    def window(self) -> int:
        return self.observed + self.new


class Net(NamedTuple):
    """What generation needs of the two-character model, as a pytree of arrays.

    ``apply`` lives outside (static): ``apply(params, x [B,2,F,262], t [B], type [B]) -> x0``.
    """

    params: Any
    stats: rep.NormStats
    motion_type: jax.Array  # int scalar
    null_type: jax.Array  # int scalar: the classifier-free-guidance null type
    schedule: Schedule


class Targets(NamedTuple):
    """Other characters' horizontal hip tracks over the window, the guidance targets."""

    hips: jax.Array  # [K, W, 2] world (x, z)
    valid: jax.Array  # [K] float 1 = a real character to keep a distance from


def make_net(params, stats: rep.NormStats, motion_type: int = 0, null_type: int = 1,
             schedule: Schedule | None = None) -> Net:
    return Net(params, rep.NormStats(jnp.asarray(stats.mean), jnp.asarray(stats.std)),
               jnp.asarray(motion_type, jnp.int32), jnp.asarray(null_type, jnp.int32),
               cosine_schedule() if schedule is None else schedule)


def net_from_model(model, motion_type: str | None = None):
    """``(apply, net)`` for a :class:`mcia.diffusion.pretrained.TwoCharacterModel`; the motion
    type defaults to the model's first."""
    module = model.module
    index = 0 if motion_type is None else model.motion_types.index(motion_type)

    def apply(params, x, t, c):
        return module.apply(params, x, t, c, deterministic=True)

    return apply, make_net(model.params, model.stats, index, model.null_motion_type)


# --------------------------------------------------------------------------- geometry


def hips_xz(features: jax.Array) -> jax.Array:
    """Horizontal pelvis track of world features ``[..., F, 262]`` -> ``[..., F, 2]``."""
    return rep.features_to_positions(features)[..., PELVIS, :][..., jnp.array([0, 2])]


def group_frame(history: jax.Array) -> rep.CanonicalFrame:
    """Canonical frame of a group from its members' observed world features ``[2, H, 262]``
    (A's pelvis and facing at the first observed frame, SPEC §2.2)."""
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


def guidance_objective(x0: jax.Array, frame: rep.CanonicalFrame, real: jax.Array, targets: Targets,
                       net: Net, config: SpaceConfig) -> jax.Array:
    """J of SPEC §4 for one group's window ``x0 [2, W, 262]`` (normalised, canonical).

    ``J_hip``: for each real member and generated frame, the sum over targets of
    ``min(|hip_a - hip_b|, tau)`` on the ground plane (world), averaged over members and frames.
    Summing over targets (rather than averaging) keeps the push on an overlapping pair the same
    whatever the number of characters in the scene. ``J_acc``: minus the mean squared
    acceleration (m/s^2) of all joints of the real members over ``seam_frames`` frames on each
    side of the observed -> generated seam.
    """
    feats = rep.denormalize(x0, net.stats)
    pos = rep.to_world(rep.features_to_positions(feats), frame)  # [2, W, 22, 3]
    h = config.observed
    w = x0.shape[1]
    member = real.astype(jnp.float32)
    objective = 0.0
    if config.hip_weight:
        hips = pos[:, :, PELVIS][..., jnp.array([0, 2])]  # [2, W, 2]
        d = jnp.sqrt(jnp.sum((hips[:, None] - targets.hips[None]) ** 2, axis=-1) + 1e-8)  # [2, K, W]
        capped = jnp.minimum(d, config.tau) * targets.valid[None, :, None]
        generated = (jnp.arange(w) >= h).astype(jnp.float32)
        per = jnp.sum(capped, axis=1) * generated[None] * member[:, None]  # [2, W]
        objective += config.hip_weight * jnp.sum(per) / jnp.maximum(jnp.sum(member) * jnp.sum(generated), 1.0)
    if config.acc_weight:
        fps = 30.0
        acc = (pos[:, 2:] - 2 * pos[:, 1:-1] + pos[:, :-2]) * fps**2  # [2, W-2, 22, 3]; acc[f] at frame f+1
        centre = jnp.arange(w - 2) + 1
        near = (jnp.abs(centre - h) <= config.seam_frames).astype(jnp.float32)
        sq = jnp.mean(jnp.sum(acc**2, axis=-1), axis=-1)  # [2, W-2]
        weight = near[None] * member[:, None]
        objective -= config.acc_weight * jnp.sum(sq * weight) / jnp.maximum(jnp.sum(weight), 1.0)
    return objective


def temporal_smoothing(frames: int, sigma: float, start: int = 0) -> np.ndarray:
    """``[frames, frames]`` row-normalised Gaussian smoothing among frames ``start..`` (the
    generated ones; earlier frames are left alone, so no step leaks into the observed frames,
    where it would be masked away); the identity if ``sigma <= 0``."""
    out = np.eye(frames, dtype=np.float32)
    if sigma <= 0 or start >= frames:
        return out
    f = np.arange(frames - start)
    k = np.exp(-0.5 * ((f[:, None] - f[None, :]) / sigma) ** 2)
    out[start:, start:] = k / k.sum(axis=1, keepdims=True)
    return out


def rigid_precondition(grad: jax.Array, stats: rep.NormStats, smooth_sigma: float = 0.0,
                       smooth_start: int = 0) -> jax.Array:
    """Turn the gradient on the pelvis's horizontal position into a rigid horizontal step of
    the whole body. grad ``[2, W, 262]`` (normalised) -> step ``[2, W, 262]``.

    The raw gradient of ``J_hip`` touches the pelvis entries only, and the network's next
    prediction mostly pulls a pelvis that left its body back; moving every joint (and the
    velocities, consistently) by the same metres keeps the body whole. The step in metres is
    the pelvis gradient in metres, ``g / std_pelvis``; each joint's normalised entry moves by
    that over its own std. The other entries keep their raw gradient. ``smooth_sigma`` (frames)
    smooths the step over time with a Gaussian (a symmetric positive operator, so still an ascent
    direction): the frames where a hip comes within tau and those where it does not would
    otherwise get different steps, a jerk inside the clip.
    """
    std_pos = stats.std[rep.POSITIONS].reshape(22, 3)
    std_vel = stats.std[rep.VELOCITIES].reshape(22, 3)
    g_pos = grad[..., rep.POSITIONS].reshape(grad.shape[:-1] + (22, 3))
    xz = jnp.array([1.0, 0.0, 1.0])
    metres = (g_pos[..., PELVIS, :] / std_pos[PELVIS]) * xz  # [2, W, 3] horizontal step in metres
    if smooth_sigma > 0:
        metres = jnp.einsum("fg,pgc->pfc", temporal_smoothing(grad.shape[-2], smooth_sigma, smooth_start), metres)
    pos_step = metres[..., None, :] / std_pos  # every joint, [2, W, 22, 3]
    vel_metres = jnp.concatenate([metres[:, 1:] - metres[:, :-1], jnp.zeros_like(metres[:, :1])], axis=1)
    vel_step = vel_metres[..., None, :] / std_vel
    raw_pos = g_pos.at[..., PELVIS, :].multiply(1.0 - xz)  # the pelvis's xz becomes the rigid step
    lead = grad.shape[:-1]
    return jnp.concatenate([
        (pos_step + raw_pos).reshape(lead + (66,)),
        (vel_step.reshape(lead + (66,)) + grad[..., rep.VELOCITIES]),
        grad[..., rep.ROTATIONS.start:],
    ], axis=-1)


def _precondition(net: Net, config: SpaceConfig):
    return ((lambda g: rigid_precondition(g, net.stats, config.guidance_smooth, config.observed))
            if config.rigid_guidance else None)


def _denoise_fn(apply, net: Net):
    return lambda x, t, c: apply(net.params, x, t, c)


def generate_group(apply, net: Net, key: jax.Array, history: jax.Array, real: jax.Array,
                   frame: rep.CanonicalFrame, targets: Targets, config: SpaceConfig,
                   observed_members: jax.Array | None = None) -> jax.Array:
    """One group's window, in the world.

    history ``[2, H, 262]`` world features; real ``[2]`` (0: virtual partner or imaginary);
    observed_members ``[2]`` (default ``real``): whose history is inpainted (a scene's first clip
    observes no one); frame: the group's canonical frame; targets: other characters' hips.
    -> ``[2, W, 262]`` world features whose first H frames are the observed ones.
    """
    chex.assert_shape(history, (2, config.observed, rep.FEATURE_DIM))
    observed_members = real if observed_members is None else observed_members * real
    observed, mask = observed_window(history, observed_members, frame, net, config.window)
    guidance_fn = None
    if config.guidance and (config.hip_weight or config.acc_weight):
        guidance_fn = lambda x0: guidance_objective(x0, frame, real, targets, net, config)  # noqa: E731
    sampler_config = dataclasses.replace(config.sampler, guidance_scale=config.guidance_scale,
                                         seam_blend=config.seam_blend)
    x0 = smp.sample(_denoise_fn(apply, net), key, observed, mask, sampler_config, net.motion_type,
                    guidance_fn=guidance_fn, schedule=net.schedule, null_motion_type=net.null_type,
                    guidance_precondition=_precondition(net, config), stats=net.stats)
    return rep.features_to_world(rep.denormalize(x0, net.stats), frame)


# --------------------------------------------------------------------------- a unit's clip


class UnitClip(NamedTuple):
    windows: jax.Array  # [4, W, 262] each character's window, world features
    slot_windows: jax.Array  # [MAX_GROUPS, 2, W, 262] per group slot (virtual partners included)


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


def unit_clip(apply, net: Net, key: jax.Array, history: jax.Array, real: jax.Array, action: jax.Array,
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
    keys = jax.random.split(key, G.MAX_GROUPS)
    w = config.window
    if config.order == "sequential":
        slot_windows = _sequential(apply, net, keys, members, hist, member_real, valid, frames, external, config,
                                   member_observed)
    else:
        slot_windows = _parallel(apply, net, keys, members, hist, member_real, valid, frames, external, config,
                                 member_observed)
    chex.assert_shape(slot_windows, (G.MAX_GROUPS, 2, w, rep.FEATURE_DIM))
    return UnitClip(_scatter_to_characters(slot_windows, action), slot_windows)


def _unit_targets(generated_hips: jax.Array, generated: jax.Array, members: jax.Array,
                  external: Targets) -> Targets:
    """Targets for one group: the unit's characters already generated (not the group's own
    members), then the external ones. generated_hips ``[4, W, 2]``, generated ``[4]``."""
    own = (jnp.arange(G.NUM_CHARACTERS)[:, None] == members[None, :]).any(axis=1)
    valid = generated * (1.0 - own)
    return Targets(jnp.concatenate([generated_hips, external.hips]),
                   jnp.concatenate([valid, external.valid]))


def _sequential(apply, net, keys, members, hist, member_real, valid, frames, external, config, observe):
    w = config.window

    def body(carry, inputs):
        gen_hips, generated = carry
        key, mem, h, real, obs, ok, yaw, origin = inputs
        targets = _unit_targets(gen_hips, generated, mem, external)
        frame = rep.CanonicalFrame(yaw, origin)

        def run(_):
            return generate_group(apply, net, key, h, real, frame, targets, config,
                                  observed_members=obs)

        window = jax.lax.cond(ok, run, lambda _: jnp.zeros((2, w, rep.FEATURE_DIM), jnp.float32), None)
        hips = hips_xz(window)  # [2, W, 2]
        # Record the real members as generated targets for the next groups.
        for k in range(2):
            c = mem[k]
            is_target = (c >= 0) & ok & (real[k] > 0)
            cc = jnp.maximum(c, 0)
            gen_hips = gen_hips.at[cc].set(jnp.where(is_target, hips[k], gen_hips[cc]))
            generated = generated.at[cc].set(jnp.where(is_target, 1.0, generated[cc]))
        return (gen_hips, generated), window

    init = (jnp.zeros((G.NUM_CHARACTERS, w, 2), jnp.float32), jnp.zeros((G.NUM_CHARACTERS,), jnp.float32))
    _, windows = jax.lax.scan(body, init, (keys, members, hist, member_real, observe, valid, frames.yaw,
                                           frames.origin))
    return windows


def _parallel(apply, net, keys, members, hist, member_real, valid, frames, external, config, observe):
    """All groups together: one scan over the DDIM steps, each group guided against the others'
    current x0 (Jacobi)."""
    s_count = G.MAX_GROUPS
    w = config.window
    observed, mask = jax.vmap(lambda h, r, y, o: observed_window(h, r, rep.CanonicalFrame(y, o), net, w))(
        hist, member_real * observe, frames.yaw, frames.origin)  # [S, 2, W, 262], [S, 2, W, 1]
    mask = jnp.broadcast_to(mask, observed.shape)
    sc = config.sampler
    timesteps = ddim_timesteps(net.schedule.num_steps, sc.num_steps)
    previous = jnp.asarray(list(timesteps[1:]) + [-1], jnp.int32)
    denoise = _denoise_fn(apply, net)
    slot_frame = rep.CanonicalFrame(frames.yaw, frames.origin)
    # Which characters each slot's members are (for excluding a group's own members).
    char_of = jnp.where(members >= 0, members, -1)  # [S, 2]
    noise_key, step_key = jax.random.split(keys[0])
    x_start = jax.random.normal(noise_key, observed.shape, jnp.float32)
    use_guidance = config.guidance and (config.hip_weight or config.acc_weight)
    guide_config = dataclasses.replace(sc, guidance_scale=config.guidance_scale)

    def align(x0):
        if not config.seam_blend:
            return x0
        return jax.vmap(lambda x, o, m: smp.align_to_observed(x, o, m, net.stats, config.seam_blend))(x0, observed, mask)

    def step(x_t, inputs):
        t, t_prev, k = inputs
        tt = jnp.full((s_count,), t, jnp.int32)
        types = jnp.full((s_count,), net.motion_type, jnp.int32)
        x_in = jax.vmap(smp.inpaint)(x_t, observed, mask) if sc.clean_observed else x_t
        x0 = denoise(x_in, tt, types)  # the network batched over groups
        if sc.cfg_scale != 1.0:
            x0_null = denoise(x_in, tt, jnp.full((s_count,), net.null_type, jnp.int32))
            x0 = x0_null + sc.cfg_scale * (x0 - x0_null)
        x0 = align(jax.vmap(smp.inpaint)(x0, observed, mask))
        if use_guidance:
            world = jax.vmap(lambda x, y, o: rep.to_world(
                rep.features_to_positions(rep.denormalize(x, net.stats)), rep.CanonicalFrame(y, o)))(
                jax.lax.stop_gradient(x0), slot_frame.yaw, slot_frame.origin)  # [S, 2, W, 22, 3]
            hips = world[:, :, :, PELVIS][..., jnp.array([0, 2])].reshape(s_count * 2, w, 2)
            real_flat = (member_real * valid[:, None]).reshape(-1)
            chars_flat = char_of.reshape(-1)

            def guide_one(x, mem, real, y, o):
                own = (chars_flat[:, None] == mem[None, :]).any(axis=1) & (chars_flat >= 0)
                targets = Targets(jnp.concatenate([hips, external.hips]),
                                  jnp.concatenate([real_flat * (1.0 - own), external.valid]))
                frame = rep.CanonicalFrame(y, o)
                return lambda z: guidance_objective(z, frame, real, targets, net, config)

            x0 = jax.vmap(lambda x, mem, real, y, o, m: smp.guide(
                x, guide_one(x, mem, real, y, o), guide_config.guidance_scale, m, _precondition(net, config)))(
                x0, members, member_real, slot_frame.yaw, slot_frame.origin, mask)
        noise = jax.random.normal(k, x_t.shape, x_t.dtype) if sc.eta > 0.0 else None
        x_prev = ddim_step(net.schedule, x_t, x0, t, t_prev, sc.eta, noise)
        return x_prev, None

    steps = (jnp.asarray(timesteps), previous, jax.random.split(step_key, sc.num_steps))
    x0, _ = jax.lax.scan(step, x_start, steps)
    x0 = align(jax.vmap(smp.inpaint)(x0, observed, mask))
    windows = jax.vmap(lambda x, y, o: rep.features_to_world(rep.denormalize(x, net.stats), rep.CanonicalFrame(y, o)))(
        x0, slot_frame.yaw, slot_frame.origin)
    return windows * valid[:, None, None, None]
