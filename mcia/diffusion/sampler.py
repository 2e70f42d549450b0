"""Sampling with inpainting and classifier guidance on x0 (docs/METHOD.md §3, the paper's
Algorithm 1), each step's update DPM-Solver++(2M)'s (the default) or DDIM's (``SamplerConfig.solver``).

One ``lax.scan`` over the sampler's steps; each step:

    x0 = g(x_u, u)                      # predict_x0 (classifier-free guidance if cfg_scale != 1)
    x0 = m ⊙ observed + (1 − m) ⊙ x0    # inpaint: keep the observed frames
    x0 = align(x0)                      # optional: blend the generated frames onto the observed ones
    x0 = x0 + s · ∇_x0 J(x0)            # guide (gradient w.r.t. x0 only, never through g)
    x_{u−1} = update(x_u, x0, u)        # DDIM, or DPM-Solver++(2M) with the previous step's x0 too

and the final window's joint positions are integrated from its velocity features, starting at
the last observed frame (``SamplerConfig.decode``, :func:`integrate_velocities`).

:func:`denoise_step` is that step for a batch of windows and :func:`denoise_loop` the scan over
it; :func:`sample` draws one two-person window with them (``jax.vmap`` it over groups), and a
caller that guides all its windows against each other's current x0 (the interaction space's
Jacobi order) passes its own ``guide_batch`` to the same loop.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import functools
from typing import Callable, Literal, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mcia import representation as rep
from mcia.data.skeleton import BONES, FOOT_JOINTS, PELVIS
from mcia.diffusion.denoiser import DenoiserApply
from mcia.diffusion.schedule import (DDIM_SPACINGS, SOLVERS, Schedule, cosine_schedule, ddim_step, ddim_timesteps,
                                    dpmpp_2m_step)

# denoise_fn(x [B, 2, F, 262], t [B] int, motion_type [B] int) -> x0 [B, 2, F, 262]
DenoiseFn = Callable[[jnp.ndarray, jnp.ndarray, jnp.ndarray], jnp.ndarray]
# guidance_fn(x0 [2, F, 262]) -> scalar J, to be maximised
GuidanceFn = Callable[[jnp.ndarray], jnp.ndarray]
_GROUND_AXES = np.array([1.0, 0.0, 1.0], np.float32)  # x, z: the ground plane (y up)


SOLVER_LABELS = {"ddim": "DDIM", "dpmpp_2m": "DPM-Solver++(2M)"}  # how tables and logs name a solver


@dataclass(frozen=True)
class SamplerConfig:
    """Sampler settings (static: changing one recompiles). How strongly a caller guides and
    whether it blends seams are the caller's settings (``SpaceConfig.guidance_scale``,
    ``SpaceConfig.seam_blend``), passed to :func:`sample` as ``guidance_scale`` and ``align``."""

    # DDIM steps over the 1000 training steps (InterGen: 50); 20 keeps the CPU cheap
    num_steps: int = dataclasses.field(default=20, metadata={"flag": "ddim-steps"})
    # Where the steps sit on the 1000 (schedule.ddim_timesteps): "linspace" ends with a call at t = 0
    # (clean input: a polish, not a denoising step); "trailing" ends at t = T/S − 1
    timestep_spacing: Literal["linspace", "trailing"] = dataclasses.field(default="linspace",
                                                                          metadata={"flag": "ddim-spacing"})
    # The update from one step to the next: "ddim" (first order, schedule.ddim_step; InterGen's) or
    # "dpmpp_2m" (DPM-Solver++(2M), schedule.dpmpp_2m_step: second order from the previous step's x0,
    # the same one network call a step; deterministic, so it needs eta 0). Measured in scenes at 4
    # steps (docs/DECISIONS.md): FID_g's excess over the paper's configuration +3.7 -> +1.5.
    # "auto": the solver the model's file recommends (its meta "sampler"; the fighting model's is
    # ddim, which 2M overshoots), else dpmpp_2m (ddim with eta > 0); see SamplerConfig.resolved
    solver: Literal["auto", "ddim", "dpmpp_2m"] = dataclasses.field(default="auto", metadata={"flag": "ddim-solver"})
    cfg_scale: float = 1.0  # classifier-free guidance; 1 = conditional model only (one network call)
    # Classifier-free guidance on the observed prefix, on the chain's first prefix_cfg_steps steps:
    # x0 = x0_u + w (x0_c − x0_u), x0_c seeing the observed entries clean (clean_observed), x0_u the
    # chain's x_t as it is, which at the first step (t = 999) is noise: the prefix unseen. A model
    # trained with prefix_prob < 1 is both. Batched into one network call of 2B on those steps; 1 = off.
    prefix_cfg_scale: float = 1.0
    prefix_cfg_steps: int = 1  # how many of the chain's first steps prefix_cfg_scale guides
    eta: float = 0.0  # DDIM stochasticity (solver "ddim" only); 0 = deterministic given the initial noise
    # Feed the observed entries to the network clean (not noised) at every step, as models trained
    # with observed-prefix conditioning (TrainConfig.prefix_prob > 0) saw them. False is plain
    # replacement inpainting, which leaves a jump at the seam (docs/DECISIONS.md).
    clean_observed: bool = True
    # Where a window's joint positions come from: "velocities" integrates the predicted per-frame
    # velocities from the last observed frame (bone lengths kept), so a clip continues its prefix;
    # "positions" reads the position features as predicted, which the trained models over-smooth
    # (joints move 0.003 m/frame against the data's 0.016) and place ~0.1 m off the prefix.
    decode: Literal["positions", "velocities"] = "velocities"
    # Per-frame pull of the integrated pose (about the pelvis) towards the position features' pose,
    # and of the integrated pelvis towards their pelvis (decode "velocities"; integrate_velocities)
    decode_anchor: float = 0.05  # measured in scenes: 0 drifts the poses (FID_g 147 against 19)
    decode_root_anchor: float = 0.02  # 0: new partners stay 1.85 m apart; 0.05: TS 0.069 against 0.053
    # Share of the planted feet's ground slide (feet the model's contact channel marks) taken off the
    # whole body at each integrated step, before the pelvis's pull (decode "velocities";
    # integrate_velocities). Measured in scenes (N = 16, random re-grouping): 0.5 cuts skating by a
    # third, PFC by 59 % and halves FID_k; 1 (in the other two placements tried) doubles contact.
    decode_foot_lock: float = 0.5

    def __post_init__(self):
        if self.decode not in ("positions", "velocities"):
            raise ValueError(f"SamplerConfig.decode must be 'positions' or 'velocities', got {self.decode!r}")
        for name in ("decode_anchor", "decode_root_anchor", "decode_foot_lock"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"SamplerConfig.{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.num_steps < 1:
            raise ValueError(f"SamplerConfig: num_steps must be >= 1, got {self.num_steps}")
        if self.timestep_spacing not in DDIM_SPACINGS:
            raise ValueError(f"SamplerConfig.timestep_spacing must be one of {DDIM_SPACINGS}, got {self.timestep_spacing!r}")
        if self.eta < 0.0:
            raise ValueError(f"SamplerConfig: eta must be >= 0, got {self.eta}")
        if self.solver not in ("auto",) + SOLVERS:
            raise ValueError(f"SamplerConfig.solver must be one of {('auto',) + SOLVERS}, got {self.solver!r}")
        if self.prefix_cfg_scale < 0.0:
            raise ValueError(f"SamplerConfig: prefix_cfg_scale must be >= 0, got {self.prefix_cfg_scale}")
        if not 0 <= self.prefix_cfg_steps <= self.num_steps:
            raise ValueError(f"SamplerConfig: prefix_cfg_steps must lie in [0, num_steps = {self.num_steps}], "
                             f"got {self.prefix_cfg_steps}")
        if self.prefix_cfg_scale != 1.0 and not self.clean_observed:
            raise ValueError("SamplerConfig: prefix_cfg_scale != 1 needs clean_observed (the conditional branch "
                             "sees the prefix clean; without it both branches are the same)")
        if self.solver == "dpmpp_2m" and self.eta != 0.0:
            raise ValueError(f"SamplerConfig: solver {self.solver!r} is deterministic; it needs eta 0, got {self.eta} "
                             "(a stochastic DDIM chain: --ddim-solver ddim)")

    def resolved(self, recommended: str | None = None) -> "SamplerConfig":
        """This config with a concrete solver: an explicit one stays; "auto" becomes ``recommended``
        (a model's, ``pretrained.recommended_solver``) when given, else "dpmpp_2m" ("ddim" when
        ``eta > 0``, the only solver that takes it). Raises ValueError for an unknown
        ``recommended`` or one that cannot take this ``eta``."""
        if self.solver != "auto":
            return self
        if recommended is not None and recommended not in SOLVERS:
            raise ValueError(f"a recommended solver must be one of {SOLVERS}, got {recommended!r}")
        default = "ddim" if self.eta > 0.0 else "dpmpp_2m"
        return dataclasses.replace(self, solver=recommended or default)


def predict_x0(
    denoise_fn: DenoiseFn,
    x_t: jnp.ndarray,
    t: jnp.ndarray,
    motion_type: jnp.ndarray,
    cfg_scale: float = 1.0,
    null_motion_type: int | None = None,
) -> jnp.ndarray:
    """``x0 = g(x_t, t)`` for a batch of windows ``x_t [B, 2, F, 262]`` at one step ``t`` (int
    scalar, or ``[B]``: one per window), motion types ``[B]`` int.

    With ``cfg_scale != 1``: ``x0_uncond + cfg_scale · (x0_cond − x0_uncond)``, both from ONE
    network call on a batch of 2B (conditional, null type).
    """
    b = x_t.shape[0]
    tt = jnp.broadcast_to(jnp.asarray(t, jnp.int32), (b,))
    motion_type = jnp.broadcast_to(jnp.asarray(motion_type, jnp.int32), (b,))
    if cfg_scale == 1.0:
        return denoise_fn(x_t, tt, motion_type)
    if null_motion_type is None:
        raise ValueError("predict_x0: cfg_scale != 1 needs null_motion_type (DenoiserConfig.null_motion_type)")
    null = jnp.full((b,), null_motion_type, jnp.int32)
    both = denoise_fn(jnp.concatenate([x_t, x_t]), jnp.concatenate([tt, tt]), jnp.concatenate([motion_type, null]))
    x0_cond, x0_uncond = both[:b], both[b:]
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


def seam_aligner(observed: jnp.ndarray, mask: jnp.ndarray, stats: rep.NormStats, blend: int) -> Callable:
    """``x0 [B, 2, F, 262] -> x0`` blended onto each window's observed prefix (:func:`align_to_observed`)
    over ``blend`` frames; observed, mask ``[B, 2, F, ...]``. The identity when ``blend`` is 0."""
    if not blend:
        return lambda x0: x0
    return lambda x0: jax.vmap(lambda x, o, m: align_to_observed(x, o, m, stats, blend))(x0, observed, mask)


def relength_bones(points: jnp.ndarray, lengths: jnp.ndarray) -> jnp.ndarray:
    """Joints ``[..., 22, 3]`` with every bone reset to ``lengths [..., 21]`` (in ``BONES`` order),
    keeping the pelvis and each bone's direction; parents are placed before their children."""
    out = [points[..., 0, :]] + [None] * (points.shape[-2] - 1)
    for b, (child, parent) in enumerate(BONES):
        d = points[..., child, :] - points[..., parent, :]
        unit = d / jnp.sqrt(jnp.sum(d * d, axis=-1, keepdims=True) + 1e-12)
        out[child] = out[parent] + lengths[..., b : b + 1] * unit
    return jnp.stack(out, axis=-2)


def integrate_velocities(x0: jnp.ndarray, mask: jnp.ndarray, stats: rep.NormStats, anchor: float = 0.0,
                         root_anchor: float = 0.0, foot_lock: float = 0.0) -> jnp.ndarray:
    """Positions of a window from its own velocity features (``SamplerConfig.decode = "velocities"``).

    x0 normalised ``[2, F, 262]``; mask broadcastable to it, 1 on each person's observed prefix of
    ``h`` frames. Per person, joints start at the last observed frame ``s = h - 1`` (the model's
    own first frame when ``h = 0``) and move by the velocities; the pose about the pelvis is pulled
    towards the position features' pose ``q`` by ``anchor`` per frame (a complementary filter: the
    velocities give the motion, the positions hold the pose, which integration alone lets drift
    over many clips), and the pelvis towards the position features' pelvis by ``root_anchor``.
    With ``o = p[t-1] + v[t-1]`` the integrated step and index 0 the pelvis, for ``t > s``:

        p[t, 0] = (1 - root_anchor) o[0] + root_anchor q[t, 0]
        p[t] = p[t, 0] + (1 - anchor) (o - o[0]) + anchor (q[t] - q[t, 0])

    With ``foot_lock > 0``, before the pelvis's pull (``root_anchor``), the whole body is moved on
    the ground by ``-foot_lock`` times the mean ground step of the foot joints whose contact
    feature (the model's own, for the step ``t-1 -> t``) is above 0.5. At 1 a planted foot stays
    where it is (up to the pelvis's pull) and the body moves about it instead of sliding it; a
    step with no foot planted is unchanged. The pelvis's pull is left out of the lock because it
    is what brings new partners together (measured: locked too, they stay apart;
    docs/DECISIONS.md).

    Each generated frame's bones are then reset to the start frame's lengths (integration drifts
    them), and the generated frames' velocities to the new positions' differences (the last frame
    keeps its own). Observed frames are returned as they are. -> normalised ``[2, F, 262]``.
    """
    f = x0.shape[1]
    frames = jnp.broadcast_to(mask, x0.shape)[..., 0]  # [2, F]
    h = jnp.sum(frames > 0, axis=1).astype(jnp.int32)  # [2]
    x = rep.denormalize(x0, stats)
    pos = rep.features_to_positions(x)  # [2, F, 22, 3]
    vel = rep.features_to_velocities(x)
    planted = (x[..., rep.CONTACTS] > 0.5).astype(pos.dtype)  # [2, F, 4], step f -> f + 1
    start = jnp.maximum(h - 1, 0)  # [2]
    after = (jnp.arange(f)[None, :] > start[:, None]).astype(pos.dtype)[..., None, None]  # [2, F, 1, 1]

    def step(p, inputs):
        q, v_prev, c_prev, moving = inputs  # [2, 22, 3] each, c_prev [2, 4], moving [2, 1, 1]
        moved = p + v_prev
        pelvis = moved[:, PELVIS:PELVIS + 1]
        nxt = pelvis + (1.0 - anchor) * (moved - pelvis) + anchor * (q - q[:, PELVIS:PELVIS + 1])
        if foot_lock > 0.0:
            weight = c_prev[..., None]  # [2, 4, 1]
            slide = jnp.sum((nxt[:, FOOT_JOINTS] - p[:, FOOT_JOINTS]) * _GROUND_AXES * weight, axis=1,
                            keepdims=True) / jnp.maximum(jnp.sum(weight, axis=1, keepdims=True), 1.0)  # [2, 1, 3]
            nxt = nxt - foot_lock * slide  # 0 with no foot planted
        nxt = nxt + root_anchor * (q[:, PELVIS:PELVIS + 1] - pelvis)  # the pelvis's pull, after the lock
        p = moving * nxt + (1.0 - moving) * q  # frames up to the start keep their positions
        return p, p

    v_prev = jnp.concatenate([jnp.zeros_like(vel[:, :1]), vel[:, :-1]], axis=1)  # v[t-1] at t
    c_prev = jnp.concatenate([jnp.zeros_like(planted[:, :1]), planted[:, :-1]], axis=1)  # contact t-1 -> t
    _, integrated = jax.lax.scan(step, pos[:, 0], (jnp.moveaxis(pos, 1, 0), jnp.moveaxis(v_prev, 1, 0),
                                                   jnp.moveaxis(c_prev, 1, 0), jnp.moveaxis(after, 1, 0)))
    integrated = jnp.moveaxis(integrated, 0, 1)  # [2, F, 22, 3]
    start_pose = jnp.take_along_axis(pos, start[:, None, None, None], axis=1)  # [2, 1, 22, 3]
    integrated = relength_bones(integrated, rep.bone_lengths(start_pose))  # no step in a limb at the seam
    new_pos = jnp.where(after > 0, integrated, pos)
    t = jnp.arange(f)[None, :, None, None]
    diffs = jnp.concatenate([new_pos[:, 1:] - new_pos[:, :-1], vel[:, -1:]], axis=1)
    new_vel = jnp.where((t >= h[:, None, None, None]) & (t < f - 1), diffs, vel)
    out = x.at[..., rep.POSITIONS].set(new_pos.reshape(2, f, -1)).at[..., rep.VELOCITIES].set(new_vel.reshape(2, f, -1))
    return jnp.where(frames[..., None] > 0, x0, rep.normalize(out, stats))  # observed frames bit for bit


def window_decoder(mask: jnp.ndarray, stats: rep.NormStats | None, config: SamplerConfig) -> Callable | None:
    """``x0 [B, 2, F, 262] -> x0`` turning the network's prediction into a window as
    ``config.decode`` asks (:func:`integrate_velocities`), mask ``[B, 2, F, ...]``; None for
    "positions" (the prediction as it is)."""
    if config.decode == "positions":
        return None
    if stats is None:
        raise ValueError('SamplerConfig.decode="velocities" needs the normalisation stats (stats=); '
                         'pass them, or use decode="positions"')
    return lambda x0: jax.vmap(lambda x, m: integrate_velocities(x, m, stats, config.decode_anchor,
                                                                 config.decode_root_anchor,
                                                                 config.decode_foot_lock))(x0, mask)


def denoise_step(
    denoise_fn: DenoiseFn,
    schedule: Schedule,
    config: SamplerConfig,
    x_t: jnp.ndarray,
    t: jnp.ndarray,
    t_prev: jnp.ndarray,
    key: jax.Array,
    observed: jnp.ndarray,
    mask: jnp.ndarray,
    motion_type: jnp.ndarray,
    null_motion_type: int | None = None,
    guide_batch: Callable[[jnp.ndarray], jnp.ndarray] | None = None,
    align: Callable[[jnp.ndarray], jnp.ndarray] | None = None,
    x0_last: jnp.ndarray | None = None,
    t_last: jnp.ndarray | int = -1,
    prefix_cfg: jnp.ndarray | bool = False,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """One step of Algorithm 1 for a batch of windows: predict x0 (one network call for the
    batch; with ``prefix_cfg`` true and ``config.prefix_cfg_scale != 1``, guided on the prefix by
    :func:`prefix_guided_x0`), inpaint, align, guide, then the solver's update (``config.solver``:
    DDIM, or DPM-Solver++(2M) from this x0 and the previous step's).

    x_t, observed, mask: ``[B, 2, F, 262]``; t, t_prev int scalars, or ``[B]`` (``t_prev < 0``: the
    last step); motion_type ``[B]``; guide_batch: ``x0 [B, ...] -> guided x0`` (e.g. each window
    guided by :func:`guide`, or a Jacobi scheme guiding all windows against each other's
    current x0); align: ``x0 -> x0`` (:func:`seam_aligner`); x0_last, t_last: the previous step's
    x0 and timestep for the "dpmpp_2m" solver (``t_last < 0`` or ``x0_last`` None: the first step,
    a DDIM update). -> (x_{t_prev}, x0) ``[B, 2, F, 262]``.
    """
    x_in = inpaint(x_t, observed, mask) if config.clean_observed else x_t
    plain = lambda: predict_x0(denoise_fn, x_in, t, motion_type, config.cfg_scale, null_motion_type)  # noqa: E731
    if config.prefix_cfg_scale != 1.0 and config.prefix_cfg_steps > 0:
        guided = lambda: prefix_guided_x0(denoise_fn, x_in, x_t, t, motion_type, config.prefix_cfg_scale,  # noqa: E731
                                          config.cfg_scale, null_motion_type)
        x0 = jax.lax.cond(jnp.asarray(prefix_cfg, bool), guided, plain)
    else:
        x0 = plain()
    x0 = inpaint(x0, observed, mask)
    if align is not None:
        x0 = align(x0)
    if guide_batch is not None:
        x0 = guide_batch(x0)
    if config.resolved().solver == "dpmpp_2m":
        if x0_last is None:
            x0_last, t_last = x0, -1
        return dpmpp_2m_step(schedule, x_t, x0, x0_last, t, t_prev, t_last), x0
    noise = window_noise(key, x_t.shape) if config.eta > 0.0 else None
    return ddim_step(schedule, x_t, x0, t, t_prev, config.eta, noise), x0


def prefix_guided_x0(denoise_fn: DenoiseFn, x_clean: jnp.ndarray, x_t: jnp.ndarray, t: jnp.ndarray,
                     motion_type: jnp.ndarray, scale: float, cfg_scale: float = 1.0,
                     null_motion_type: int | None = None) -> jnp.ndarray:
    """Classifier-free guidance on the observed prefix: ``x0_u + scale · (x0_c − x0_u)`` with
    ``x0_c`` predicted from ``x_clean`` (the observed entries clean) and ``x0_u`` from ``x_t`` (as
    the chain carries them), both from one :func:`predict_x0` on a batch of 2B. x_clean, x_t:
    ``[B, 2, F, 262]``; t, motion_type: scalars or ``[B]``. -> ``[B, 2, F, 262]``."""
    chex.assert_equal_shape([x_clean, x_t])
    b = x_t.shape[0]
    tt = jnp.broadcast_to(jnp.asarray(t, jnp.int32), (b,))
    types = jnp.broadcast_to(jnp.asarray(motion_type, jnp.int32), (b,))
    both = predict_x0(denoise_fn, jnp.concatenate([x_clean, x_t]), jnp.concatenate([tt, tt]),
                      jnp.concatenate([types, types]), cfg_scale, null_motion_type)
    x0_c, x0_u = both[:b], both[b:]
    return x0_u + scale * (x0_c - x0_u)


def window_noise(key: jax.Array, shape: tuple[int, ...]) -> jnp.ndarray:
    """Standard normal noise of ``shape [B, ...]`` from one key, or from ``[B]`` keys (raw
    ``[B, 2]``), one per window: window b then gets what one key ``key[b]`` draws for a batch of
    one, so a window batched with others is drawn as it would be alone."""
    if jnp.ndim(key) == 2:
        chex.assert_axis_dimension(key, 0, shape[0])
        return jax.vmap(lambda k: jax.random.normal(k, shape[1:], jnp.float32))(key)
    return jax.random.normal(key, shape, jnp.float32)


class Denoised(NamedTuple):
    """The sampler's result: ``x0`` (blended onto the observed frames if an ``align`` was given)
    and ``raw``, the same before the final blend — what the seam looked like as the model made it."""

    x0: jnp.ndarray
    raw: jnp.ndarray


def denoise_loop(denoise_fn: DenoiseFn, schedule: Schedule, config: SamplerConfig, key: jax.Array,
                 observed: jnp.ndarray, mask: jnp.ndarray, motion_type: jnp.ndarray,
                 null_motion_type: int | None = None, guide_batch: Callable | None = None,
                 align: Callable | None = None, stats: rep.NormStats | None = None) -> Denoised:
    """The whole chain for a batch ``observed, mask [B, 2, F, 262]``: one ``lax.scan`` of
    :func:`denoise_step` over the DDIM steps, from noise drawn with ``key`` (one key, or ``[B]``
    keys: each window drawn as :func:`sample` draws it alone with its key), and the final window
    decoded as ``config.decode`` asks (``stats`` needed for "velocities"). Decoding only the final
    window, not every step's x0, is measured: decoded at every step, partners drift apart
    (unconditional median hip distance 0.98 m against the data's 0.72). -> :class:`Denoised`."""
    decode = window_decoder(jnp.broadcast_to(mask, observed.shape), stats, config)
    timesteps = ddim_timesteps(schedule.num_steps, config.num_steps, config.timestep_spacing)
    previous = np.append(timesteps[1:], -1).astype(np.int32)  # -1: the last step lands on x0
    last = np.insert(timesteps[:-1], 0, -1).astype(np.int32)  # the step before (-1: none), for dpmpp_2m
    if jnp.ndim(key) == 2:  # one key per window
        noise_key, step_key = jnp.swapaxes(jax.vmap(jax.random.split)(key), 0, 1)
        step_keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, config.num_steps))(step_key), 0, 1)
    else:
        noise_key, step_key = jax.random.split(key)
        step_keys = jax.random.split(step_key, config.num_steps)
    prefix_cfg = np.arange(config.num_steps) < config.prefix_cfg_steps  # the steps guided on the prefix
    steps = (jnp.asarray(timesteps), jnp.asarray(previous), jnp.asarray(last), step_keys, jnp.asarray(prefix_cfg))

    def step(carry, inputs):
        x_t, x0_last = carry
        t, t_prev, t_last, k, guided = inputs
        x_prev, x0 = denoise_step(denoise_fn, schedule, config, x_t, t, t_prev, k, observed, mask, motion_type,
                                  null_motion_type, guide_batch, align, x0_last, t_last, guided)
        return (x_prev, x0), None

    x_start = window_noise(noise_key, observed.shape)
    (x0, _), _ = jax.lax.scan(step, (x_start, jnp.zeros_like(x_start)), steps)
    raw = inpaint(x0, observed, mask)
    if decode is not None:
        raw = decode(raw)
    return Denoised(raw if align is None else align(raw), raw)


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
    guidance_scale: float = 1.0,
    align_blend: int = 0,
    stats: rep.NormStats | None = None,
    return_raw: bool = False,
):
    """Draw one two-person window by DDIM with inpainting and guidance (Algorithm 1).

    observed: ``[2, F, 262]`` normalised features (anything where unobserved); mask: ``[2, F, 262]``
    or broadcastable (e.g. ``[2, F, 1]``), 1 on observed entries (a virtual partner: all 0);
    stats: the normalisation statistics (needed by seam blending and ``config.decode = "velocities"``);
    motion_type: int scalar; guidance_fn: ``[2, F, 262] -> scalar`` to maximise, stepped by
    ``guidance_scale`` (s), or None (no guidance is compiled); align_blend: seam blending frames
    (:func:`align_to_observed`; needs ``stats``). ``null_motion_type`` is required when
    ``config.cfg_scale != 1``. Returns x0 ``[2, F, 262]``, equal to ``observed`` exactly where
    ``mask == 1`` (with ``return_raw``: :class:`Denoised` of such windows, ``raw`` un-blended).
    Deterministic per key; ``jax.vmap`` over (key, observed, mask, motion_type) for many groups.
    """
    observed = jnp.asarray(observed, jnp.float32)
    mask = _check_window(observed, mask)
    motion_type = jnp.asarray(motion_type, jnp.int32)
    chex.assert_rank(motion_type, 0)
    schedule = cosine_schedule() if schedule is None else schedule
    if align_blend and stats is None:
        raise ValueError("sample: seam blending (align_blend) needs the normalisation stats (stats=)")
    align = seam_aligner(observed[None], mask[None], stats, align_blend) if align_blend else None
    guide_batch = None
    if guidance_fn is not None:
        guide_batch = lambda x0: guide(x0[0], guidance_fn, guidance_scale, mask, guidance_precondition)[None]  # noqa: E731
    out = denoise_loop(denoise_fn, schedule, config, key, observed[None], mask[None], motion_type[None],
                       null_motion_type, guide_batch, align, stats)
    out = Denoised(out.x0[0], out.raw[0])
    return out if return_raw else out.x0


def make_denoise_fn(model, params) -> DenoiseFn:
    """``(x, t, motion_type) -> x0`` from a flax denoiser and its parameters (inference mode)."""
    return functools.partial(DenoiserApply(model.config), params)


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
