"""Motion metrics on hand-made motions, and the sample-quality experiment end to end."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcia.data.skeleton import BONES, FOOT_JOINTS, LEFT_ANKLE, LEFT_FOOT
from mcia.evaluation import motion_metrics as mm

REPO = Path(__file__).resolve().parents[1]
DUETS = REPO.parent / "shared" / "data" / "cmu_duets"

variants = pytest.mark.parametrize("variant", [lambda f: f, jax.jit], ids=["eager", "jit"])

FRAMES = 12


def standing(frames: int = FRAMES) -> np.ndarray:
    """``[frames, 22, 3]``: a still body with every joint 0.3 m above its parent, feet on the floor."""
    body = np.zeros((22, 3), np.float32)
    for child, parent in BONES:
        body[child] = body[parent] + np.array([0.0, 0.3, 0.0])
    body[:, 1] -= body[:, 1].min() - 1.0  # lift everything off the floor ...
    body[FOOT_JOINTS, 1] = 0.01  # ... except the feet
    return np.broadcast_to(body, (frames, 22, 3)).copy()


def pair(distance: float, frames: int = FRAMES) -> np.ndarray:
    """``[2, frames, 22, 3]``: two still bodies, pelvises ``distance`` apart along x."""
    a = standing(frames)
    b = standing(frames) + np.array([distance, 0.0, 0.0], np.float32)
    return np.stack([a, b])


@variants
def test_constant_velocity_has_zero_jerk_and_a_kink_does_not(variant):
    t = np.arange(FRAMES, dtype=np.float32)[:, None, None]
    moving = standing() + t * np.array([0.03, 0.0, -0.02], np.float32)
    assert float(variant(mm.mean_jerk)(jnp.asarray(moving))) == pytest.approx(0.0, abs=1e-5)
    kicked = moving.copy()
    kicked[6:, 5, 2] += 0.1  # one joint jumps 0.1 m in z at frame 6
    curve = np.asarray(variant(mm.jerk_curve)(jnp.asarray(kicked)))
    assert curve.shape == (FRAMES - 3,)
    # Third difference of a step: 0.1 * (1, -2, 1) spread over the three windows that see it.
    np.testing.assert_allclose(curve[3:6], [0.1, 0.2, 0.1], atol=1e-5)
    assert np.all(curve[:3] < 1e-5) and np.all(curve[6:] < 1e-5)
    assert float(mm.mean_jerk(jnp.asarray(kicked))) == pytest.approx(0.4 / (FRAMES - 3), abs=1e-5)


@variants
def test_jerk_takes_the_l1_norm_max_over_joints(variant):
    motion = standing().copy()
    motion[6:, 3] += np.array([0.01, 0.02, -0.03], np.float32)  # L1 0.06
    motion[6:, 4] += np.array([0.05, 0.0, 0.0], np.float32)  # L1 0.05
    assert float(np.asarray(variant(mm.jerk_curve)(jnp.asarray(motion)))[3]) == pytest.approx(0.06, abs=1e-6)


@variants
def test_standing_feet_do_not_skate_and_sliding_ones_do(variant):
    still = standing()
    assert float(variant(mm.foot_skating)(jnp.asarray(still))) == 0.0
    slide = still.copy()
    slide[:, LEFT_ANKLE, 0] += 0.02 * np.arange(FRAMES)  # planted left ankle sliding 2 cm a frame
    slide[:, LEFT_ANKLE, 1] += 0.012 * np.arange(FRAMES)  # vertical motion is not skating
    got = float(variant(mm.foot_skating)(jnp.asarray(slide)))
    # One of the four foot joints slides 0.02 m a frame while in contact (below 0.12 m at both
    # ends of the step: it rises 0.012 a frame from 0.01, so the steps 0->1 .. 8->9).
    in_contact = 9
    assert got == pytest.approx(0.02 * in_contact / (3 * (FRAMES - 1) + in_contact), rel=1e-4)
    lifted = slide.copy()
    lifted[:, FOOT_JOINTS, 1] += 0.5  # the same sliding in the air is not skating
    assert float(mm.foot_skating(jnp.asarray(lifted))) == 0.0
    # Toes have a lower threshold (0.05 m): a toe at 0.08 m is in the air.
    toe = still.copy()
    toe[:, LEFT_FOOT, 1] = 0.08
    toe[:, LEFT_FOOT, 2] += 0.05 * np.arange(FRAMES)
    assert float(mm.foot_skating(jnp.asarray(toe))) == 0.0
    slides, contact = mm.foot_slides(jnp.asarray(slide))
    assert slides.shape == contact.shape == (FRAMES - 1, 4)


@variants
def test_partner_distance_and_penetration_share(variant):
    windows = np.stack([pair(0.8), pair(0.1)])  # [2, 2, F, 22, 3]
    windows[1, 1, FRAMES // 2 :, :, 2] += 0.6  # the second pair steps 0.6 m apart in z halfway
    d = np.asarray(variant(mm.partner_hip_distance)(jnp.asarray(windows)))
    assert d.shape == (2, FRAMES)
    np.testing.assert_allclose(d[0], 0.8, atol=1e-6)
    np.testing.assert_allclose(d[1, : FRAMES // 2], 0.1, atol=1e-6)
    np.testing.assert_allclose(d[1, FRAMES // 2 :], np.hypot(0.1, 0.6), atol=1e-6)
    share = np.asarray(variant(mm.penetration_share)(jnp.asarray(windows)))
    np.testing.assert_allclose(share, [0.0, 0.5])
    np.testing.assert_allclose(np.asarray(mm.penetration_share(jnp.asarray(windows), threshold=0.9)), [1.0, 1.0])
    # Height does not count: a partner 0.1 m away but 2 m higher still penetrates.
    up = pair(0.1)
    up[1, :, :, 1] += 2.0
    assert float(mm.penetration_share(jnp.asarray(up))) == 1.0
    # The distance has a finite gradient even when the hips coincide (guidance uses it).
    grad = jax.grad(lambda p: jnp.sum(mm.partner_hip_distance(p)))(jnp.asarray(pair(0.0)))
    assert np.all(np.isfinite(np.asarray(grad)))


@variants
def test_bone_length_error(variant):
    body = standing()
    reference = np.asarray(mm.bone_lengths(jnp.asarray(body[0])))
    assert float(variant(mm.bone_length_error)(jnp.asarray(body), reference)) == pytest.approx(0.0, abs=1e-6)
    stretched = body.copy()
    stretched[:, 15] += np.array([0.0, 0.21, 0.0], np.float32)  # head (a leaf) 0.21 m further from the neck
    assert float(variant(mm.bone_length_error)(jnp.asarray(stretched), reference)) == pytest.approx(0.01, abs=1e-6)
    per_person = np.asarray(mm.bone_length_error(jnp.asarray(np.stack([body, stretched])), np.stack([reference] * 2)))
    np.testing.assert_allclose(per_person, [0.0, 0.01], atol=1e-6)


def test_bad_shapes_are_clear_errors():
    with pytest.raises(ValueError, match="partner_hip_distance.*\\[..., 2, frames, 22, 3\\]"):
        mm.partner_hip_distance(jnp.zeros((3, FRAMES, 22, 3)))
    with pytest.raises(ValueError, match="jerk_curve.*frames >= 4"):
        mm.mean_jerk(jnp.zeros((3, 22, 3)))
    with pytest.raises(ValueError, match="reference_lengths"):
        mm.bone_length_error(jnp.zeros((FRAMES, 22, 3)), jnp.zeros((22,)))


# ----------------------------------------------------------------------------- end to end


@pytest.mark.skipif(not DUETS.is_dir(), reason="../shared/data/cmu_duets not present")
def test_sample_quality_end_to_end(tmp_path):
    from experiments import sample_quality
    from denoiser_helpers import held_out_duets
    from test_pretrained import train_tiny

    duets = held_out_duets(tmp_path, DUETS)
    model = train_tiny(tmp_path / "run", window=16)
    out = tmp_path / "quality"
    result = sample_quality.main([
        "--model", model, "--out", str(out), "--samples", "4", "--ddim-steps", "2", "--animated", "2",
        "--data", str(duets), "--cache", str(tmp_path / "cache"), "--observed-frames", "5",
        "--decode", "positions",  # positions as the network predicts them: an untrained one does not continue
    ])
    for key in ("fid_k", "fid_g", "fid_i", "inpainted_fid_k", "data_fid_k", "data_fid_g", "data_fid_i",
                "median_partner_hip_distance_m", "data_median_partner_hip_distance_m", "penetration_share",
                "data_penetration_share", "foot_skating", "data_foot_skating", "bone_length_error_m",
                "mean_jerk", "data_mean_jerk", "inpainted_foot_skating", "inpainted_mean_jerk", "seconds"):
        assert np.isfinite(result[key]), key
    for key in ("seam_jump_m", "seam_jump_body_m", "seam_jerk_peak", "data_seam_jump_m", "data_seam_jerk_peak"):
        assert np.isfinite(result[key]), key
    # Real dancers continue themselves (a pelvis step of a few cm); an untrained model does not.
    assert 0.002 < result["data_seam_jump_m"] < 0.05 and result["seam_jump_m"] > 3 * result["data_seam_jump_m"]
    goals = result["goals"]
    assert set(goals) >= {"inpainted_seam_jump_m", "inpainted_seam_jerk_peak", "unconditional_penetration_share",
                          "inpainted_median_partner_hip_distance_m", "unconditional_foot_skating", "all"}
    assert goals["inpainted_seam_jump_m"] == {"value": result["seam_jump_m"], "target": 0.05, "met": False}
    low, high = goals["unconditional_median_partner_hip_distance_m"]["target"]
    assert low == pytest.approx(0.85 * result["data_median_partner_hip_distance_m"], abs=1e-5) and high > low
    assert goals["all"] is False
    # Real windows are far closer to each other than an untrained model's are to them.
    assert result["data_fid_k"] < result["inpainted_fid_k"] and result["data_fid_g"] < result["fid_g"]
    # Held-out data: two real dancers at salsa distance, on their own median skeletons.
    assert 0.3 < result["data_median_partner_hip_distance_m"] < 1.5
    assert result["data_bone_length_error_m"] < 0.01
    # An untrained model's windows are no bodies: far off the real skeletons.
    assert result["bone_length_error_m"] > 5 * result["data_bone_length_error_m"]
    record = json.loads((out / "quality.json").read_text())
    assert record["data"]["test_pairs"] == ["05", "12"] and record["frames"] == 16
    for name in ("hip_distance.png", "samples_unconditional.gif", "samples_inpainted.gif",
                 "keyframes_inpainted.png"):
        assert (out / name).stat().st_size > 1000, name


def test_sample_quality_missing_model_is_one_clear_error(tmp_path, capsys):
    from experiments import sample_quality
    from mcia.cli import run_main

    with pytest.raises(SystemExit) as exit_info:
        run_main(lambda: sample_quality.main(["--model", str(tmp_path / "none.msgpack")]))
    assert exit_info.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "experiments.train_diffusion" in err[0]


@variants
def test_partner_drift_is_the_change_of_hip_distance_after_the_last_observed_frame(variant):
    from mcia.evaluation.held_out import window_metrics

    windows = np.stack([pair(0.8), pair(0.8)])
    windows[0, 1, :, :, 0] += 0.01 * np.arange(FRAMES)[:, None]  # B walks away, 1 cm a frame
    references = jnp.asarray(np.stack([mm.bone_lengths(jnp.asarray(standing()[0]))] * 2))
    metrics = variant(window_metrics, static_argnames="start") if variant is jax.jit else window_metrics
    whole = metrics(jnp.asarray(windows), references, start=0)
    assert float(whole["partner_drift_m"]) == pytest.approx(0.01 * (FRAMES - 1) / 2, abs=1e-5)
    after = metrics(jnp.asarray(windows), references, start=4)  # from frame 3 to the last
    assert float(after["partner_drift_m"]) == pytest.approx(0.01 * (FRAMES - 1 - 3) / 2, abs=1e-5)
