"""Seam jump and seam jerk on hand-built motions."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_sample_quality import standing

from mcia.evaluation import seams

FRAMES, SEAM = 24, 10


def walking(velocity=(0.01, 0.0, 0.02), frames: int = FRAMES) -> np.ndarray:
    """``[frames, 22, 3]``: the standing body moving at a constant velocity (m/frame)."""
    t = np.arange(frames, dtype=np.float32)[:, None, None]
    return standing(frames) + t * np.asarray(velocity, np.float32)


@pytest.mark.parametrize("variant", ["eager", "jit"])
def test_a_hand_built_jump_gives_the_hand_value(variant):
    clip = walking()
    clip[SEAM:] += np.array([0.03, 0.0, 0.04], np.float32)  # the whole body jumps at the seam
    clip[SEAM:, 5] += np.array([0.0, 0.22, 0.0], np.float32)  # one joint a further 0.22 m
    pelvis, body = seams.pelvis_seam_jump, seams.body_seam_jump
    if variant == "jit":
        pelvis, body = jax.jit(pelvis, static_argnames="seam"), jax.jit(body, static_argnames="seam")
    step = np.array([0.01 + 0.03, 0.0, 0.02 + 0.04])  # constant velocity plus the jump
    assert float(pelvis(jnp.asarray(clip), seam=SEAM)) == pytest.approx(np.linalg.norm(step), abs=1e-6)
    other = np.linalg.norm(step + np.array([0.0, 0.22, 0.0]))
    assert float(body(jnp.asarray(clip), seam=SEAM)) == pytest.approx((21 * np.linalg.norm(step) + other) / 22, abs=1e-6)
    # Away from the seam only the walking step is left.
    assert float(seams.pelvis_seam_jump(jnp.asarray(clip), SEAM + 3)) == pytest.approx(np.hypot(0.01, 0.02), abs=1e-6)


def test_seam_jerk_window_is_centred_on_the_seam():
    clip = walking()
    clip[SEAM:, 7, 2] += 0.1  # one joint steps 0.1 m at the seam: third difference 0.1 (1, -2, 1)
    window = np.asarray(jax.jit(seams.seam_jerk_window, static_argnames=("seam", "half"))(jnp.asarray(clip), SEAM, 4))
    assert window.shape == (9,)
    np.testing.assert_allclose(window[3:6], [0.1, 0.2, 0.1], atol=1e-5)
    assert np.all(window[:3] < 1e-5) and np.all(window[6:] < 1e-5)


def test_summarize_pools_sequences_with_a_seam_only():
    smooth = walking()
    jumped = walking()
    jumped[SEAM:] += np.array([0.0, 0.0, 0.3], np.float32)
    far = walking()
    far[SEAM:] += np.array([5.0, 0.0, 0.0], np.float32)  # a virtual partner: no seam, must not count
    positions = jnp.asarray(np.stack([np.stack([smooth, far]), np.stack([jumped, far])]))  # [2, 2, F, 22, 3]
    scores = seams.seam_scores(positions, SEAM, half=3)
    assert scores["pelvis_jump"].shape == (2, 2) and scores["jerk_window"].shape == (2, 2, 7)
    summary = seams.summarize(scores, weight=np.array([[1, 0], [1, 0]]))
    assert summary["sequences"] == 2
    walk = np.hypot(0.01, 0.02)
    assert summary["seam_jump_m"] == pytest.approx((walk + np.hypot(0.01, 0.32)) / 2, abs=1e-6)
    # Mean of one clean and one 0.3 m step: 0.3 * 2 / 2 at the centre entry (offset 0).
    assert summary["seam_jerk_peak"] == pytest.approx(0.3, abs=1e-5) and summary["seam_jerk_peak_offset"] == 0
    assert seams.summarize(scores)["seam_jump_m"] > 1.0  # with the partner counted, the median is off
    with pytest.raises(ValueError, match="no sequence has a seam"):
        seams.summarize(scores, weight=np.zeros((2, 2)))


def test_bad_seams_are_clear_errors():
    clip = jnp.asarray(walking())
    with pytest.raises(ValueError, match=r"seam .* \[1, 23\], got 24"):
        seams.pelvis_seam_jump(clip, FRAMES)
    with pytest.raises(ValueError, match="at most half = 8 fits"):
        seams.seam_jerk_window(clip, SEAM, 9)
    assert seams.fitting_half(FRAMES, SEAM) == 8 and seams.fitting_half(16, 5) == 3 and seams.fitting_half(40, 10) == 8
    seams.seam_jerk_window(jnp.zeros((16, 22, 3)), 5, seams.fitting_half(16, 5))  # what fits, fits
    with pytest.raises(ValueError, match="no jerk window fits seam 1"):
        seams.fitting_half(FRAMES, 1)
    with pytest.raises(ValueError, match=r"positions must be \[..., frames >= 2, 22, 3\]"):
        seams.body_seam_jump(jnp.zeros((FRAMES, 21, 3)), SEAM)
