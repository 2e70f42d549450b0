"""DDIM sampling with inpainting and classifier guidance on x0 (SPEC §3, the paper's Algorithm 1).

One ``lax.scan`` over the DDIM steps; each step:

    x0 = g(x_u, u)                      # predict_x0 (classifier-free guidance if cfg_scale != 1)
    x0 = m ⊙ observed + (1 − m) ⊙ x0    # inpaint: keep the observed frames
    x0 = align(x0)                      # optional: blend the generated frames onto the observed ones
    x0 = x0 + s · ∇_x0 J(x0)            # guide (gradient w.r.t. x0 only, never through g)
    x_{u−1} = DDIM(x_u, x0, u)

:func:`sample` draws one two-person window; ``jax.vmap`` it over groups. The three per-step
pieces are public so that a caller (e.g. a Jacobi scheme guiding all groups against each
other's current x0) can build its own scan from them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mcia import representation as rep
from mcia.diffusion.schedule import Schedule, cosine_schedule, ddim_step, ddim_timesteps

# denoise_fn(x [B, 2, F, 262], t [B] int, motion_type [B] int) -> x0 [B, 2, F, 262]
DenoiseFn = Callable[[jnp.ndarray, jnp.ndarray, jnp.ndarray], jnp.ndarray]
# guidance_fn(x0 [2, F, 262]) -> scalar J, to be maximised
GuidanceFn = Callable[[jnp.ndarray], jnp.ndarray]


@dataclass(frozen=True)
class SamplerConfig:
    """DDIM sampler settings (static: changing one recompiles)."""

    num_steps: int = 20  # DDIM steps over the 1000 training steps (InterGen: 50); 20 keeps CPU cheap
    cfg_scale: float = 1.0  # classifier-free guidance; 1 = conditional model only (one network call)
    guidance_scale: float = 1.0  # s in x0 + s · ∇J(x0)
    eta: float = 0.0  # DDIM stochasticity; 0 = deterministic given the initial noise
    # Feed the observed entries to the network clean (not noised) at every step, as models trained
    # with observed-prefix conditioning (TrainConfig.prefix_prob > 0) saw them. False is plain
    # replacement inpainting, which leaves a jump at the seam (docs/DECISIONS.md).
    clean_observed: bool = True
    # Seam blending (frames; 0 = off): after inpainting, each person's generated frames are moved
    # to continue from its last observed frame — the offset at the seam (root on the ground plane,
    # and each joint's residual) fades out with a smoothstep over this many frames, so position
    # and velocity are continuous at the seam. Needs the normalisation stats (``sample(stats=)``).
    seam_blend: int = 0

    def __post_init__(self):
        if self.num_steps < 1:
            raise ValueError(f"SamplerConfig: num_steps must be >= 1, got {self.num_steps}")
        if self.eta < 0.0:
            raise ValueError(f"SamplerConfig: eta must be >= 0, got {self.eta}")
        if self.seam_blend < 0:
            raise ValueError(f"SamplerConfig: seam_blend must be >= 0 frames, got {self.seam_blend}")


def predict_x0(
    denoise_fn: DenoiseFn,
    x_t: jnp.ndarray,
    t: jnp.ndarray,
    motion_type: jnp.ndarray,
    cfg_scale: float = 1.0,
    null_motion_type: int | None = None,
) -> jnp.ndarray:
    """``x0 = g(x_t, t)`` for one window ``x_t [2, F, 262]``; t, motion_type int scalars.

    With ``cfg_scale != 1``: ``x0_uncond + cfg_scale · (x0_cond − x0_uncond)``, both from ONE
    network call on a batch of two (conditional, null type).
    """
    t = jnp.asarray(t, jnp.int32)
    motion_type = jnp.asarray(motion_type, jnp.int32)
    if cfg_scale == 1.0:
        return denoise_fn(x_t[None], t[None], motion_type[None])[0]
    if null_motion_type is None:
        raise ValueError("predict_x0: cfg_scale != 1 needs null_motion_type (DenoiserConfig.null_motion_type)")
    both = denoise_fn(
        jnp.stack([x_t, x_t]),
        jnp.stack([t, t]),
        jnp.stack([motion_type, jnp.asarray(null_motion_type, jnp.int32)]),
    )
    x0_cond, x0_uncond = both[0], both[1]
    return x0_uncond + cfg_scale * (x0_cond - x0_uncond)


def inpaint(x0: jnp.ndarray, observed: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """``m ⊙ observed + (1 − m) ⊙ x0``. Where ``m = 0`` the result is x0 untouched, so garbage
    (even NaN) in the unobserved entries of ``observed`` never leaks; where ``m = 1`` it is
    ``observed`` exactly."""
    blended = mask * observed + (1.0 - mask) * x0
    return jnp.where(mask > 0, blended, x0)


def guide(
    x0: jnp.ndarray, guidance_fn: GuidanceFn, guidance_scale: float, mask: jnp.ndarray,
    precondition: Callable[[jnp.ndarray], jnp.ndarray] | None = None,
) -> jnp.ndarray:
    """``x0 + s · (1 − m) ⊙ P(∇_x0 J(x0))``, P the identity unless ``precondition`` is given
    (e.g. the interaction space turns a hip gradient into a rigid step of the whole body).

    The gradient is taken w.r.t. x0 alone (``stop_gradient``: no backpropagation through the
    network). It is masked to the unobserved entries: the observed frames are kept exactly
    (they are re-inpainted every step anyway), so moving them would only feed the next network
    call a noised context that disagrees with the observation.
    """
    grad = jax.grad(lambda x: jnp.asarray(guidance_fn(x), jnp.float32).reshape(()))(jax.lax.stop_gradient(x0))
    if precondition is not None:
        grad = precondition(grad)
    return x0 + guidance_scale * (1.0 - mask) * grad


def _check_window(observed: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """Validate ``observed [2, F, D]`` and broadcast ``mask`` to it (float32)."""
    if observed.ndim != 3 or observed.shape[0] != 2:
        raise ValueError(f"sample: observed must be [2, frames, features], got {observed.shape}")
    try:
        shape = np.broadcast_shapes(jnp.shape(mask), observed.shape)
    except ValueError:
        shape = None
    if shape != observed.shape:
        raise ValueError(f"sample: mask {jnp.shape(mask)} does not broadcast to observed {observed.shape}")
    return jnp.broadcast_to(jnp.asarray(mask, jnp.float32), observed.shape)


def smoothstep_fade(frames: int, start: jnp.ndarray, blend: int) -> jnp.ndarray:
    """``[frames]`` weights: 1 before ``start``, fading to 0 by a smoothstep (zero slope at both
    ends) over ``blend`` frames from ``start`` on."""
    s = jnp.clip((jnp.arange(frames) - start) / max(blend, 1), 0.0, 1.0)
    return 1.0 - s * s * (3.0 - 2.0 * s)


def align_to_observed(x0: jnp.ndarray, observed: jnp.ndarray, mask: jnp.ndarray, stats: rep.NormStats,
                      blend: int) -> jnp.ndarray:
    """Blend each person's generated frames onto its observed prefix (SamplerConfig.seam_blend).

    x0, observed: normalised ``[2, F, 262]``; mask broadcastable to them, 1 on a prefix of frames
    per person (a person with none observed is left as it is). The first generated frame is
    expected where the last two observed frames' velocity takes it: ``2 p[h-1] - p[h-2]``. The offset
    from there to the generated ``p[h]`` (the whole body, on the ground plane, plus each joint's
    residual in 3-D) is added to the generated frames with weight ``smoothstep_fade``; velocities
    get the matching differences, so both stay continuous. -> normalised ``[2, F, 262]``.
    """
    f = x0.shape[1]
    frames = jnp.broadcast_to(mask, x0.shape)[..., 0]  # [2, F]
    h = jnp.sum(frames > 0, axis=1).astype(jnp.int32)  # [2] observed prefix length
    x = rep.denormalize(x0, stats)
    obs = rep.denormalize(observed, stats)

    def one(xp, op, hp):
        pos = rep.features_to_positions(xp)  # [F, 22, 3]
        vel = rep.features_to_velocities(xp)
        last = jnp.maximum(hp - 1, 0)
        obs_pos = rep.features_to_positions(op)
        # Constant-velocity extrapolation from the last two observed frames (one frame: no motion).
        expected = 2.0 * obs_pos[last] - obs_pos[jnp.maximum(hp - 2, 0)]  # [22, 3]
        offset = expected - pos[jnp.minimum(hp, f - 1)]  # [22, 3]
        fade = smoothstep_fade(f, hp, blend) * (jnp.arange(f) >= hp)  # [F], 0 on observed frames
        fade = jnp.where(hp > 0, fade, 0.0)
        shift = fade[:, None, None] * offset[None]  # [F, 22, 3]
        new_pos = pos + shift
        # v[t] = p[t+1] - p[t]: add the change of the shift (the last frame keeps its own velocity).
        dshift = jnp.concatenate([shift[1:] - shift[:-1], jnp.zeros_like(shift[:1])], axis=0)
        new_vel = vel + dshift * (jnp.arange(f) >= hp)[:, None, None]
        out = xp.at[:, rep.POSITIONS].set(new_pos.reshape(f, -1))
        return out.at[:, rep.VELOCITIES].set(new_vel.reshape(f, -1))

    aligned = jax.vmap(one)(x, obs, h)
    return rep.normalize(aligned, stats)


def sample(
    denoise_fn: DenoiseFn,
    key: jax.Array,
    observed: jnp.ndarray,
    mask: jnp.ndarray,
    config: SamplerConfig,
    motion_type,
    guidance_fn: GuidanceFn | None = None,
    schedule: Schedule | None = None,
    null_motion_type: int | None = None,
    guidance_precondition: Callable[[jnp.ndarray], jnp.ndarray] | None = None,
    stats: rep.NormStats | None = None,
) -> jnp.ndarray:
    """Draw one two-person window by DDIM with inpainting and guidance (Algorithm 1).

    observed: ``[2, F, 262]`` normalised features (anything where unobserved); mask: ``[2, F, 262]``
    or broadcastable (e.g. ``[2, F, 1]``), 1 on observed entries (a virtual partner: all 0);
    motion_type: int scalar; guidance_fn: ``[2, F, 262] -> scalar`` to maximise, or None (no
    guidance is compiled). ``null_motion_type`` is required when ``config.cfg_scale != 1``.
    Returns x0 ``[2, F, 262]``, equal to ``observed`` exactly where ``mask == 1``.
    Deterministic per key; ``jax.vmap`` over (key, observed, mask, motion_type) for many groups.
    """
    observed = jnp.asarray(observed, jnp.float32)
    mask = _check_window(observed, mask)
    motion_type = jnp.asarray(motion_type, jnp.int32)
    chex.assert_rank(motion_type, 0)
    schedule = cosine_schedule() if schedule is None else schedule
    if config.seam_blend and stats is None:
        raise ValueError("sample: SamplerConfig.seam_blend needs the normalisation stats (stats=)")
    align = (lambda x: align_to_observed(x, observed, mask, stats, config.seam_blend)) if config.seam_blend else (lambda x: x)

    timesteps = ddim_timesteps(schedule.num_steps, config.num_steps)
    previous = np.append(timesteps[1:], -1).astype(np.int32)  # -1: the last step lands on x0
    noise_key, step_key = jax.random.split(key)
    steps = (jnp.asarray(timesteps), jnp.asarray(previous), jax.random.split(step_key, config.num_steps))

    def step(x_t, inputs):
        t, t_prev, k = inputs
        x_in = inpaint(x_t, observed, mask) if config.clean_observed else x_t
        x0 = predict_x0(denoise_fn, x_in, t, motion_type, config.cfg_scale, null_motion_type)
        x0 = align(inpaint(x0, observed, mask))
        if guidance_fn is not None:
            x0 = guide(x0, guidance_fn, config.guidance_scale, mask, guidance_precondition)
        noise = jax.random.normal(k, x_t.shape, x_t.dtype) if config.eta > 0.0 else None
        return ddim_step(schedule, x_t, x0, t, t_prev, config.eta, noise), None

    x_start = jax.random.normal(noise_key, observed.shape, jnp.float32)
    x0, _ = jax.lax.scan(step, x_start, steps)
    return align(inpaint(x0, observed, mask))


def make_denoise_fn(model, params) -> DenoiseFn:
    """``(x, t, motion_type) -> x0`` from a flax denoiser and its parameters (inference mode)."""
    return lambda x, t, c: model.apply(params, x, t, c, deterministic=True)


def make_sampler(
    model,
    params,
    config: SamplerConfig,
    guidance_fn: GuidanceFn | None = None,
    schedule: Schedule | None = None,
):
    """Jitted ``(key, observed [2, F, 262], mask, motion_type) -> x0 [2, F, 262]`` for a flax
    :class:`~mcia.diffusion.denoiser.InteractionDenoiser`. Parameters are a jit argument (not
    baked-in constants); compiles once per window shape."""
    schedule = cosine_schedule() if schedule is None else schedule
    null_type = model.config.null_motion_type

    @jax.jit
    def run(params, schedule, key, observed, mask, motion_type):
        return sample(
            make_denoise_fn(model, params), key, observed, mask, config, motion_type,
            guidance_fn=guidance_fn, schedule=schedule, null_motion_type=null_type,
        )

    return lambda key, observed, mask, motion_type: run(params, schedule, key, observed, mask, motion_type)
