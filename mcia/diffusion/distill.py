"""Sampler distillation: a student that takes one DDIM step where its teacher takes several.

Progressive distillation (Salimans & Ho 2022) in one round. The student is the same network,
started from the teacher, and sampled on the ``S``-step DDIM grid ``t_0 > t_1 > ... > t_{S-1}``
(:func:`~mcia.diffusion.schedule.ddim_timesteps`; ``t_S = -1`` is the clean sample). For a noised
window ``z_t = √ᾱ_t x + √(1 − ᾱ_t) ε`` at a student step ``t = t_i``, the teacher runs ``k``
deterministic DDIM steps from ``z_t`` to ``z'' = z_{t_{i+1}}`` with the sampler's inpainting (the
observed frames fed clean and kept in every x0, :func:`~mcia.diffusion.sampler.denoise_step`).
The student's target is the x0 for which ONE DDIM step from ``z_t`` lands on ``z''``:

    x̃ = (z'' − r z_t) / (√ᾱ'' − r √ᾱ_t),   r = √(1 − ᾱ'') / √(1 − ᾱ_t)

(``ᾱ'' = 1`` at the end, where ``x̃ = z''`` is the teacher's clean window), and the loss is the
training loss (:func:`~mcia.diffusion.losses.diffusion_loss`: MSE plus InterGen's geometric
terms) between the student's x0 and ``x̃``. Inpainting, classifier guidance on x0 and the window
decode are the sampler's and work unchanged on the student; a student is sampled at the step
count it was distilled for (``SamplerConfig.num_steps = distill_steps``).
"""

from __future__ import annotations

from typing import Callable

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mcia.diffusion.sampler import SamplerConfig, denoise_step, inpaint
from mcia.diffusion.schedule import Schedule, ddim_timesteps, q_sample

# teacher_fn(x [B, 2, F, 262], t [B] int, motion_type [B] int) -> x0 [B, 2, F, 262] (inference mode)
TeacherFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
# The teacher's steps are the sampler's (clean observed input, inpainting, eta 0, one network call);
# num_steps is unused here (the steps are given).
TEACHER_SAMPLER = SamplerConfig(solver="ddim")  # a student learns to jump DDIM steps of the teacher


def student_grid(num_train_steps: int, student_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The student's DDIM steps and where each lands: ``(t [S], t_next [S])`` int32, ``t_next``
    ending in -1 (the clean sample) — exactly the grid :func:`~mcia.diffusion.sampler.denoise_loop`
    samples at ``num_steps = S``."""
    t = ddim_timesteps(num_train_steps, student_steps)
    return t, np.append(t[1:], -1).astype(np.int32)


def teacher_substeps(t: jax.Array, t_next: jax.Array, substeps: int) -> jax.Array:
    """``[B, k + 1]`` int32 teacher timesteps from ``t [B]`` to ``t_next [B]`` (-1 allowed) in
    ``k = substeps`` even steps: ``round(t + (t_next − t) j / k)`` for ``j < k`` (never below 0),
    ``t_next`` at ``j = k``. A repeated timestep is a DDIM step that changes nothing."""
    if substeps < 1:
        raise ValueError(f"teacher_substeps: substeps must be >= 1, got {substeps}")
    j = jnp.arange(substeps + 1, dtype=jnp.float32) / substeps
    t = jnp.asarray(t, jnp.float32)[:, None]
    t_next = jnp.asarray(t_next, jnp.int32)[:, None]
    inner = jnp.maximum(jnp.round(t + (t_next.astype(jnp.float32) - t) * j), 0.0).astype(jnp.int32)
    return jnp.where(jnp.arange(substeps + 1)[None] == substeps, t_next, inner)


def teacher_jump(teacher_fn: TeacherFn, schedule: Schedule, z_t: jax.Array, t: jax.Array, t_next: jax.Array,
                 observed: jax.Array, mask: jax.Array, motion_type: jax.Array, substeps: int) -> jax.Array:
    """The teacher's ``k`` DDIM steps (eta 0) with the sampler's inpainting from ``z_t`` at ``t [B]``
    to ``t_next [B]``. z_t, observed ``[B, 2, F, 262]``; mask broadcastable to them (1 = observed).
    -> ``z_{t_next}`` ``[B, 2, F, 262]`` (the clean window where ``t_next = -1``)."""
    chex.assert_equal_shape([z_t, observed])
    times = teacher_substeps(t, t_next, substeps)  # [B, k + 1]

    unused_key = jax.random.PRNGKey(0)  # eta 0: no noise is drawn

    def step(z, pair):
        tj, tj1 = pair
        z_next, _ = denoise_step(teacher_fn, schedule, TEACHER_SAMPLER, z, tj, tj1, unused_key, observed, mask,
                                 motion_type)
        return z_next, None

    z, _ = jax.lax.scan(step, z_t, (times[:, :-1].T, times[:, 1:].T))
    return z


def one_step_target(schedule: Schedule, z_t: jax.Array, z_next: jax.Array, t: jax.Array,
                    t_next: jax.Array) -> jax.Array:
    """The x0 whose single DDIM step (eta 0) from ``z_t`` at ``t [B]`` lands on ``z_next`` at
    ``t_next [B]`` (-1: the clean sample, then the result is ``z_next``). -> ``[B, ...]``."""
    chex.assert_equal_shape([z_t, z_next])
    shape = (-1,) + (1,) * (z_t.ndim - 1)
    a_t = schedule.alphas_cumprod[t].reshape(shape)
    a_n = jnp.where(t_next < 0, 1.0, schedule.alphas_cumprod[jnp.maximum(t_next, 0)]).reshape(shape)
    r = jnp.sqrt(1.0 - a_n) / jnp.sqrt(1.0 - a_t)
    return (z_next - r * z_t) / (jnp.sqrt(a_n) - r * jnp.sqrt(a_t))


def distill_batch(teacher_fn: TeacherFn, schedule: Schedule, x0: jax.Array, given: jax.Array, step_index: jax.Array,
                  noise: jax.Array, motion_type: jax.Array, student_steps: int, substeps: int
                  ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A batch of student inputs and targets from clean windows.

    x0, noise ``[B, 2, F, 262]`` normalised; given ``[B, 2, F, 1]`` 1 on the observed frames (fed
    clean, as the sampler does); step_index ``[B]`` int in ``[0, S)``: the student step each window
    is noised to. -> (network input ``[B, 2, F, 262]``, t ``[B]``, target x0 ``[B, 2, F, 262]``,
    equal to x0 on the observed frames).
    """
    chex.assert_equal_shape([x0, noise])
    grid_t, grid_next = student_grid(schedule.num_steps, student_steps)
    t = jnp.asarray(grid_t)[step_index]
    t_next = jnp.asarray(grid_next)[step_index]
    z_t = q_sample(schedule, x0, t, noise)
    z_next = teacher_jump(teacher_fn, schedule, z_t, t, t_next, x0, given, motion_type, substeps)
    target = inpaint(one_step_target(schedule, z_t, z_next, t, t_next), x0, given)
    return inpaint(z_t, x0, given), t, jax.lax.stop_gradient(target)
