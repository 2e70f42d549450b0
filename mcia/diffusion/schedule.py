"""Cosine noise schedule, forward noising and the sampler's updates (DDIM, DPM-Solver++(2M)).

The schedule is a NamedTuple of arrays, so it is a pytree: pass it into ``jit``-ed functions
as an argument, never close over a global. Timesteps index the schedule from 0 (least noise)
to ``num_steps - 1`` (almost pure noise); ``t_prev = -1`` in :func:`ddim_step` means "the clean
sample".
"""

from __future__ import annotations

import math
from typing import NamedTuple

import chex
import jax.numpy as jnp
import numpy as np


class Schedule(NamedTuple):
    """Diffusion noise schedule; every field is ``[num_steps]`` float32."""

    betas: jnp.ndarray
    alphas: jnp.ndarray
    alphas_cumprod: jnp.ndarray
    alphas_cumprod_prev: jnp.ndarray  # alphas_cumprod[t - 1], with 1 at t = 0
    sqrt_alphas_cumprod: jnp.ndarray
    sqrt_one_minus_alphas_cumprod: jnp.ndarray

    @property
    def num_steps(self) -> int:
        return int(self.betas.shape[0])


def cosine_schedule(num_steps: int = 1000, s: float = 0.008, max_beta: float = 0.999) -> Schedule:
    """Nichol & Dhariwal's cosine schedule: ``ᾱ(τ) ∝ cos²((τ + s) / (1 + s) · π/2)``, τ = t / T.

    ``β_t = min(1 − ᾱ(t+1)/ᾱ(t), max_beta)``; ``ᾱ`` is then recomputed as ``cumprod(1 − β)`` so
    the arrays stay mutually consistent after clipping. Computed in float64, stored float32.
    """
    if num_steps < 1:
        raise ValueError(f"cosine_schedule: num_steps must be >= 1, got {num_steps}")
    if not 0.0 < max_beta < 1.0:
        raise ValueError(f"cosine_schedule: max_beta must lie in (0, 1), got {max_beta}")
    tau = np.arange(num_steps + 1, dtype=np.float64) / num_steps
    f = np.cos((tau + s) / (1.0 + s) * math.pi / 2.0) ** 2
    betas = np.minimum(1.0 - f[1:] / f[:-1], max_beta)
    return schedule_from_betas(betas)


def schedule_from_betas(betas) -> Schedule:
    """Build every derived array from ``betas [num_steps]`` (each in (0, 1))."""
    betas = np.asarray(betas, dtype=np.float64)
    if betas.ndim != 1 or not np.all((betas > 0.0) & (betas < 1.0)):
        raise ValueError(f"schedule_from_betas: need a 1-D array of values in (0, 1), got {betas!r}")
    alphas = 1.0 - betas
    alphas_cumprod = np.cumprod(alphas)
    alphas_cumprod_prev = np.concatenate([[1.0], alphas_cumprod[:-1]])
    f32 = lambda a: jnp.asarray(a, dtype=jnp.float32)  # noqa: E731
    return Schedule(
        betas=f32(betas),
        alphas=f32(alphas),
        alphas_cumprod=f32(alphas_cumprod),
        alphas_cumprod_prev=f32(alphas_cumprod_prev),
        sqrt_alphas_cumprod=f32(np.sqrt(alphas_cumprod)),
        sqrt_one_minus_alphas_cumprod=f32(np.sqrt(1.0 - alphas_cumprod)),
    )


def _per_sample(coef: jnp.ndarray, x: jnp.ndarray) -> jnp.ndarray:
    """Reshape a scalar or ``[B]`` coefficient so it broadcasts against ``x [B, ...]``."""
    return jnp.reshape(coef, coef.shape + (1,) * (x.ndim - coef.ndim))


def q_sample(schedule: Schedule, x0: jnp.ndarray, t: jnp.ndarray, noise: jnp.ndarray) -> jnp.ndarray:
    """Forward noising ``x_t = √ᾱ_t · x0 + √(1 − ᾱ_t) · ε``.

    x0, noise: ``[B, ...]`` (e.g. ``[B, 2, frames, 262]``); t: ``[B]`` int (or a scalar int, then
    x0 may be any shape). Returns ``x_t`` shaped like x0.
    """
    chex.assert_equal_shape([x0, noise])
    t = jnp.asarray(t)
    if t.ndim > 1 or (t.ndim == 1 and (x0.ndim == 0 or t.shape[0] != x0.shape[0])):
        raise ValueError(f"q_sample: t must be a scalar or [B] with B = x0.shape[0]; got t {t.shape}, x0 {x0.shape}")
    a = _per_sample(schedule.sqrt_alphas_cumprod[t], x0)
    b = _per_sample(schedule.sqrt_one_minus_alphas_cumprod[t], x0)
    return a * x0 + b * noise


DDIM_SPACINGS = ("linspace", "trailing")
SOLVERS = ("ddim", "dpmpp_2m")


def ddim_timesteps(num_train_steps: int, num_sample_steps: int, spacing: str = "linspace") -> np.ndarray:
    """A descending sub-sequence of training timesteps for the DDIM sampler.

    ``spacing``: "linspace" spreads them evenly over ``[num_train_steps − 1, ..., 0]`` (the first
    DDIM implementations), so the last network call is at t = 0, where the input is already clean
    (√(1 − ᾱ_0) ≈ 0.006 under the cosine schedule) and only polishes; "trailing" (Lin et al. 2024,
    "Common diffusion noise schedules and sample steps are flawed") takes
    ``round(T − i T / S) − 1`` for ``i = 0..S−1`` (1000, 4 steps: 999, 749, 499, 249), so every
    call denoises and the last one lands on x0 from a real noise level.

    Returns ``[num_sample_steps]`` int32 (static: a NumPy array, so it can size a ``lax.scan``).
    """
    if not 1 <= num_sample_steps <= num_train_steps:
        raise ValueError(
            f"ddim_timesteps: num_sample_steps must lie in [1, {num_train_steps}], got {num_sample_steps}"
        )
    if spacing not in DDIM_SPACINGS:
        raise ValueError(f"ddim_timesteps: spacing must be one of {DDIM_SPACINGS}, got {spacing!r}")
    if spacing == "trailing":
        steps = np.round(num_train_steps - np.arange(num_sample_steps) * num_train_steps / num_sample_steps) - 1
        return steps.astype(np.int32)
    if num_sample_steps == 1:
        return np.array([num_train_steps - 1], dtype=np.int32)
    steps = np.round(np.linspace(0, num_train_steps - 1, num_sample_steps)).astype(np.int32)
    return steps[::-1].copy()


def ddim_step(
    schedule: Schedule,
    x_t: jnp.ndarray,
    x0_pred: jnp.ndarray,
    t: jnp.ndarray,
    t_prev: jnp.ndarray,
    eta: float = 0.0,
    noise: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """One DDIM update (Song et al. 2021, eq. 12) from ``x_t`` to ``x_{t_prev}`` given a predicted x0.

    ``ε̂ = (x_t − √ᾱ_t x0) / √(1 − ᾱ_t)``;
    ``x_prev = √ᾱ_prev x0 + √(1 − ᾱ_prev − σ²) ε̂ + σ z``,
    ``σ = η √((1 − ᾱ_prev)/(1 − ᾱ_t)) √(1 − ᾱ_t/ᾱ_prev)``.
    ``t_prev < 0`` means the end of the chain: ``ᾱ_prev = 1``, so the result is exactly x0.

    x_t, x0_pred: same shape ``[...]`` (or ``[B, ...]`` with t, t_prev ``[B]``); t, t_prev int.
    ``noise`` (shaped like x_t) is required when ``eta > 0``.
    """
    chex.assert_equal_shape([x_t, x0_pred])
    t = jnp.asarray(t)
    t_prev = jnp.asarray(t_prev)
    alpha_t = _per_sample(schedule.alphas_cumprod[t], x_t)
    final = t_prev < 0
    alpha_prev = jnp.where(final, 1.0, schedule.alphas_cumprod[jnp.maximum(t_prev, 0)])
    alpha_prev = _per_sample(alpha_prev, x_t)
    eps = (x_t - jnp.sqrt(alpha_t) * x0_pred) / jnp.sqrt(1.0 - alpha_t)
    if eta == 0.0:
        sigma = jnp.zeros_like(alpha_t)
    else:
        if noise is None:
            raise ValueError("ddim_step: eta > 0 needs a noise array shaped like x_t")
        chex.assert_equal_shape([x_t, noise])
        sigma = eta * jnp.sqrt((1.0 - alpha_prev) / (1.0 - alpha_t) * (1.0 - alpha_t / alpha_prev))
    direction = jnp.sqrt(jnp.maximum(1.0 - alpha_prev - sigma**2, 0.0)) * eps
    x_prev = jnp.sqrt(alpha_prev) * x0_pred + direction
    if eta != 0.0:
        x_prev = x_prev + sigma * noise
    # Exactly x0 at the end, not x0 up to rounding of sqrt(1.0) and 0 * eps.
    return jnp.where(_per_sample(final, x_t), x0_pred, x_prev)


def _log_snr_half(alpha_cumprod: jnp.ndarray) -> jnp.ndarray:
    """``λ = log(α / σ)`` with ``α = √ᾱ``, ``σ = √(1 − ᾱ)`` (half the log signal-to-noise ratio)."""
    return 0.5 * (jnp.log(alpha_cumprod) - jnp.log1p(-alpha_cumprod))


def dpmpp_2m_step(
    schedule: Schedule,
    x_t: jnp.ndarray,
    x0_pred: jnp.ndarray,
    x0_last: jnp.ndarray,
    t: jnp.ndarray,
    t_prev: jnp.ndarray,
    t_last: jnp.ndarray,
) -> jnp.ndarray:
    """One DPM-Solver++(2M) update (Lu et al. 2022, "DPM-Solver++", Algorithm 2) from ``x_t`` to
    ``x_{t_prev}``, the data-prediction multistep solver of second order: the same one network
    call a step as DDIM, with the previous step's x0 used to correct the direction.

    With ``α = √ᾱ``, ``σ = √(1 − ᾱ)``, ``λ = log(α/σ)``, ``h = λ_prev − λ_t`` and
    ``r = (λ_t − λ_last) / h``:

        D = (1 + 1/(2r)) · x0_pred − 1/(2r) · x0_last
        x_prev = (σ_prev / σ_t) · x_t − α_prev · (e^{−h} − 1) · D

    ``t_last`` is the timestep that ``x0_last`` was predicted at; ``t_last < 0`` means there is
    none (the chain's first step), and then ``D = x0_pred``: exactly the DDIM update (η = 0). The
    chain's last step (``t_prev < 0``) is also taken at first order, returning x0_pred exactly
    (λ_prev = ∞ there; DPM-Solver++'s "lower order final", which keeps few-step chains stable).
    x_t, x0_pred, x0_last: ``[...]`` (or ``[B, ...]`` with t, t_prev, t_last ``[B]``); t's int.
    """
    chex.assert_equal_shape([x_t, x0_pred, x0_last])
    t, t_prev, t_last = (jnp.asarray(a) for a in (t, t_prev, t_last))
    final = t_prev < 0
    first = t_last < 0
    a_t = schedule.alphas_cumprod[t]
    a_prev = schedule.alphas_cumprod[jnp.maximum(t_prev, 0)]
    a_last = schedule.alphas_cumprod[jnp.maximum(t_last, 0)]
    lam_t, lam_prev, lam_last = _log_snr_half(a_t), _log_snr_half(a_prev), _log_snr_half(a_last)
    h = lam_prev - lam_t
    r = jnp.where(first, 1.0, (lam_t - lam_last) / h)
    w = jnp.where(first | final, 0.0, 0.5 / r)  # the weight of the correction
    d = x0_pred + _per_sample(w, x_t) * (x0_pred - x0_last)
    ratio = _per_sample(jnp.sqrt((1.0 - a_prev) / (1.0 - a_t)), x_t)
    coef = _per_sample(jnp.sqrt(a_prev) * -jnp.expm1(-h), x_t)
    x_prev = ratio * x_t + coef * d
    return jnp.where(_per_sample(final, x_t), x0_pred, x_prev)
