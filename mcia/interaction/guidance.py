"""Classifier guidance of the interaction space (the paper's eqs. 4-6): the objective ``J`` a
group's window climbs at every denoising step, and the preconditioner that turns its hip
gradient into a rigid, time-smoothed step of the whole body.

``J = lambda_hip J_hip + lambda_acc J_acc``:

- ``J_hip`` (eq. 4): for each real member and generated frame, the sum over the other
  characters (the guidance *targets*) of ``min(|hip_a - hip_b|, tau)`` on the ground plane,
  averaged over members and frames — a social distance of ``tau`` metres;
- ``J_acc`` (eq. 5): minus the mean squared joint acceleration (m/s^2) over ``seam_frames``
  frames each side of the observed -> generated seam;
- ``J_partner`` (not in the paper, off by default, ``lambda_partner``): minus the mean over
  generated frames of ``max(|hip_a - hip_b| - partner_distance, 0)`` between the group's two real
  members, a pull that brings a couple together (measured: by sliding them).

The gradient is taken with respect to x0 alone (eq. 6, ``x0 + s * P(grad J)``), never through
the network.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcia import representation as rep
from mcia.data.skeleton import FPS, PELVIS
from mcia.diffusion.sampler import smoothstep_fade


@dataclasses.dataclass(frozen=True)
class GuidanceConfig:
    """Settings of the cross-group guidance (static: changing one recompiles)."""

    # --no-guidance: no cross-group guidance at all (the independent-pairs baseline)
    enabled: bool = dataclasses.field(default=True, metadata={"flag": "guidance"})
    tau: float = 1.0  # social-distance threshold of J_hip, metres (proxemics' personal space)
    hip_weight: float = 1.0  # lambda_hip
    # lambda_acc (J_acc in (m/s^2)^2), the paper's seam smoothness; with clips decoded from their
    # velocities its effect is small (N = 16, 8 seeds: TS 0.050 against 0.051 off; docs/DECISIONS.md)
    acc_weight: float = 3e-6
    # lambda_partner (not in the paper): pulls the two real members of a group towards each other
    # while their hips are more than partner_distance apart, a hinge on the ground plane (measured,
    # docs/DECISIONS.md "A pull between partners"); 0: off, the paper's objective
    partner_weight: float = 0.0
    partner_distance: float = 0.7  # metres, about the data's median partner hip distance (salsa held-out: 0.72)
    seam_frames: int = 5  # frames on each side of the seam that J_acc looks at
    guidance_scale: float = 10.0  # s; measured: non-partner closeness 7.9 % off, 1.5 % at 3, 0.15 % at 10
    rigid_guidance: bool = True  # the hip gradient moves the whole body (see rigid_precondition)
    guidance_smooth: float = 4.0  # frames (Gaussian sigma) over which the rigid hip step is smoothed
    # Frames over which the rigid hip step grows from 0 at the first generated frame (which must
    # follow the last observed one: decoded from velocities, a step there would be dropped)
    guidance_ramp: int = 10

    @property
    def active(self) -> bool:
        """Whether any guidance is compiled at all."""
        return self.enabled and bool(self.hip_weight or self.acc_weight or self.partner_weight)


class Targets(NamedTuple):
    """Other characters' horizontal hip tracks over the window, the guidance targets."""

    hips: jax.Array  # [K, W, 2] world (x, z)
    valid: jax.Array  # [K] float 1 = a real character to keep a distance from


def hips_xz(features: jax.Array) -> jax.Array:
    """Horizontal pelvis track of world features ``[..., F, 262]`` -> ``[..., F, 2]``."""
    return rep.features_to_positions(features)[..., PELVIS, :][..., jnp.array([0, 2])]


def guidance_objective(x0: jax.Array, frame: rep.CanonicalFrame, real: jax.Array, targets: Targets,
                       stats: rep.NormStats, observed: int, config: GuidanceConfig) -> jax.Array:
    """``J`` (eqs. 4-5, plus ``J_partner`` when ``partner_weight`` is set) for one group's window ``x0 [2, W, 262]`` (normalised, canonical) whose
    first ``observed`` frames are observed; real ``[2]`` (0: virtual partner or imaginary).

    Summing ``J_hip`` over targets (rather than averaging) keeps the push on an overlapping pair
    the same whatever the number of characters in the scene. -> scalar, to be maximised.
    """
    feats = rep.denormalize(x0, stats)
    pos = rep.to_world(rep.features_to_positions(feats), frame)  # [2, W, 22, 3]
    w = x0.shape[1]
    member = real.astype(jnp.float32)
    objective = 0.0
    hips = pos[:, :, PELVIS][..., jnp.array([0, 2])]  # [2, W, 2]
    generated = (jnp.arange(w) >= observed).astype(jnp.float32)
    if config.hip_weight:
        d = jnp.sqrt(jnp.sum((hips[:, None] - targets.hips[None]) ** 2, axis=-1) + 1e-8)  # [2, K, W]
        capped = jnp.minimum(d, config.tau) * targets.valid[None, :, None]
        per = jnp.sum(capped, axis=1) * generated[None] * member[:, None]  # [2, W]
        objective += config.hip_weight * jnp.sum(per) / jnp.maximum(jnp.sum(member) * jnp.sum(generated), 1.0)
    if config.partner_weight:
        d = jnp.sqrt(jnp.sum((hips[0] - hips[1]) ** 2, axis=-1) + 1e-8)  # [W]
        beyond = jnp.maximum(d - config.partner_distance, 0.0) * generated * member[0] * member[1]
        objective -= config.partner_weight * jnp.sum(beyond) / jnp.maximum(jnp.sum(generated), 1.0)
    if config.acc_weight:
        acc = (pos[:, 2:] - 2 * pos[:, 1:-1] + pos[:, :-2]) * float(FPS) ** 2  # [2, W-2, 22, 3]; acc[f] at f+1
        centre = jnp.arange(w - 2) + 1
        near = (jnp.abs(centre - observed) <= config.seam_frames).astype(jnp.float32)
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
                       smooth_start: int = 0, ramp: int = 0) -> jax.Array:
    """Turn the gradient on the pelvis's horizontal position into a rigid horizontal step of
    the whole body. grad ``[2, W, 262]`` (normalised) -> step ``[2, W, 262]``.

    The raw gradient of ``J_hip`` touches the pelvis entries only, and the network's next
    prediction mostly pulls a pelvis that left its body back; moving every joint (and the
    velocities, consistently) by the same metres keeps the body whole. The step in metres is
    the pelvis gradient in metres, ``g / std_pelvis``; each joint's normalised entry moves by
    that over its own std. The other entries keep their raw gradient. ``smooth_sigma`` (frames)
    smooths the step over time with a Gaussian (a symmetric positive operator, so still an ascent
    direction): the frames where a hip comes within tau and those where it does not would
    otherwise get different steps, a jerk inside the clip. ``ramp`` (frames) scales the step by a
    smoothstep from 0 at frame ``smooth_start`` (the first generated frame) to 1, so that the
    step never moves the seam: it becomes a change of the velocities that the positions follow
    (still an ascent direction: a non-negative diagonal scaling).
    """
    std_pos = stats.std[rep.POSITIONS].reshape(22, 3)
    std_vel = stats.std[rep.VELOCITIES].reshape(22, 3)
    g_pos = grad[..., rep.POSITIONS].reshape(grad.shape[:-1] + (22, 3))
    xz = jnp.array([1.0, 0.0, 1.0])
    metres = (g_pos[..., PELVIS, :] / std_pos[PELVIS]) * xz  # [2, W, 3] horizontal step in metres
    if smooth_sigma > 0:
        metres = jnp.einsum("fg,pgc->pfc", temporal_smoothing(grad.shape[-2], smooth_sigma, smooth_start), metres)
    if ramp > 0:
        metres = metres * (1.0 - smoothstep_fade(grad.shape[-2], smooth_start, ramp))[:, None]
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


def preconditioner(stats: rep.NormStats, observed: int, config: GuidanceConfig):
    """The step map ``grad [2, W, 262] -> step`` the config asks for (None: the raw gradient)."""
    if not config.rigid_guidance:
        return None
    return lambda g: rigid_precondition(g, stats, config.guidance_smooth, observed, config.guidance_ramp)
