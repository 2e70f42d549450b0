"""The SBU Kinect loader on real files, the validity mask in the loss, malformed rows."""

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcia import representation as rep
from mcia.data import sbu
from mcia.data.dataset import DatasetConfig, prepare
from mcia.data.skeleton import LEFT_SHOULDER, RIGHT_SHOULDER
from mcia.diffusion.losses import diffusion_loss
from mcia.diffusion.train import loss_mask

REPO = Path(__file__).resolve().parents[1]
SBU = REPO.parent / "shared" / "data" / "sbu_interaction"
needs_data = pytest.mark.skipif(not SBU.is_dir(), reason="../shared/data/sbu_interaction not present")


@pytest.fixture(scope="module")
def loaded():
    seqs, levels = sbu.load_sequences(SBU, None)
    return seqs, levels, [sbu.to_motion(s, levels[s.set]) for s in seqs]


@needs_data
def test_read_real_file():
    frames, pos = sbu.read_skeleton_file(SBU / "s01s02" / "08" / "002" / "skeleton_pos.txt")
    assert pos.shape == (2, len(frames), 15, 3) and pos.dtype == np.float32
    assert np.all(np.diff(frames) == 1)
    # Camera frame: depth 1-3.2 m, head above the feet.
    assert 0.9 < np.median(pos[..., 2]) < 3.2
    assert np.all(pos[:, :, 0, 1] > pos[:, :, 11, 1])


@needs_data
def test_levelled_floor_and_sizes(loaded):
    seqs, levels, motions = loaded
    assert len(motions) == 282
    tilts = [lv.tilt_deg for lv in levels.values()]
    assert 2.0 < min(tilts) and max(tilts) < 20.0  # SOURCE.md: 4.6-19 degrees
    lowest_ankle = np.concatenate([m.positions[:, :, [7, 8], 1].min(axis=2).ravel() for m in motions])
    assert abs(np.median(lowest_ankle) - sbu.ANKLE_HEIGHT_M) < 0.02  # planted feet on the floor
    assert np.percentile(lowest_ankle, 5) > -0.03
    allp = np.concatenate([m.positions.reshape(-1, 22, 3) for m in motions])
    shoulder = np.linalg.norm(allp[:, LEFT_SHOULDER] - allp[:, RIGHT_SHOULDER], axis=-1)
    assert abs(np.median(shoulder) - 0.304) < 0.01  # SOURCE.md: 0.304 m
    thigh = np.linalg.norm(allp[:, 1] - allp[:, 4], axis=-1)
    assert abs(np.median(thigh) - 0.43) < 0.02
    # Levelled: the mean pelvis-to-neck direction is vertical (about 9 deg off in the camera frame).
    def mean_up_angle(pelvis, neck):
        up = neck - pelvis
        m = (up / np.linalg.norm(up, axis=-1, keepdims=True)).mean(axis=0)
        return np.degrees(np.arccos(m[1] / np.linalg.norm(m)))

    cam = np.concatenate([s.positions.reshape(-1, 15, 3) for s in seqs])
    assert mean_up_angle(0.5 * (cam[:, 9] + cam[:, 12]), cam[:, 1]) > 6.0
    assert mean_up_angle(allp[:, 0], allp[:, 12]) < 2.5
    # 30 fps: 2F - 1 frames from F.
    assert all(m.positions.shape[1] == 2 * s.positions.shape[1] - 1 for s, m in zip(seqs, motions))


@needs_data
def test_partner_distance_per_class(loaded):
    seqs, _, motions = loaded
    source_md = {"01": 0.99, "02": 0.90, "03": 1.20, "04": 0.80, "05": 1.18, "06": 0.44, "07": 1.35, "08": 0.95}
    for cls, want in source_md.items():
        d = np.concatenate([np.linalg.norm(m.positions[0, :, 0] - m.positions[1, :, 0], axis=-1)
                            for s, m in zip(seqs, motions) if s.cls == cls])
        assert abs(np.median(d) - want) < 0.03, (cls, np.median(d), want)


@needs_data
def test_facing_and_toes(loaded):
    seqs, _, motions = loaded
    share = []
    for s, m in zip(seqs, motions):
        if s.cls in ("04", "08"):
            f = np.asarray(rep.facing_direction(m.positions))  # [2, F, 3]
            to = m.positions[::-1, :, 0] - m.positions[:, :, 0]
            share.append(np.sum(f[..., [0, 2]] * to[..., [0, 2]], axis=-1).ravel() > 0)
    assert np.concatenate(share).mean() > 0.9  # people face each other when they push or punch
    p = motions[0].positions
    assert np.all(p[..., 10, 1] >= 0.0) and np.all(p[..., 10, 1] <= p[..., 7, 1])


def _link_sets(tmp_path: Path, sets) -> Path:
    d = tmp_path / "sbu"
    d.mkdir()
    for s in sets:
        os.symlink(SBU / s, d / s)
    return d


@needs_data
def test_dataset_split_by_set_and_masks(tmp_path):
    root = _link_sets(tmp_path, ["s01s02", "s02s01", "s03s04", "s06s04", "s07s01"])
    dataset, path, rebuilt = prepare(DatasetConfig(bvh_dir=str(root), cache=str(tmp_path / "cache"), stride=4))
    assert rebuilt and path.name.startswith("sbu_")
    meta = dataset.meta
    assert meta["source"] == "sbu_kinect" and meta["classes"] == ["03", "04", "08"]
    assert meta["test_pairs"] == ["s06s04", "s07s01"]
    assert not set(meta["train_pairs"]) & set(meta["test_pairs"])
    assert dataset.train.shape[1:] == (2, 40, 262) and dataset.train_valid.shape == dataset.train.shape[:1] + (40,)
    np.testing.assert_array_equal(dataset.feature_valid[rep.ROTATIONS], 0.0)
    np.testing.assert_array_equal(dataset.feature_valid[rep.POSITIONS], 1.0)
    padded = dataset.train_valid.min(axis=1) == 0
    assert meta["padded_windows"] >= padded.sum() > 0
    # Padded frames repeat the last real frame; valid frames are a prefix.
    v = dataset.train_valid[padded][0]
    assert np.all(np.diff(v) <= 0)
    mask = dataset.train_mask()
    assert mask.shape == (len(dataset.train), 1, 40, 262)
    # Cached re-read gives the same masks.
    again, _, rebuilt2 = prepare(DatasetConfig(bvh_dir=str(root), cache=str(tmp_path / "cache"), stride=4))
    assert not rebuilt2
    np.testing.assert_array_equal(again.train_valid, dataset.train_valid)


def _window(seed=0, frames=12):
    rng = np.random.default_rng(seed)
    base = rng.normal(scale=0.2, size=(22, 3)).astype(np.float32) + np.array([0, 1.0, 0], np.float32)
    t = np.arange(frames + 1)[:, None, None] * 0.03
    pos = np.stack([base + t * np.array([0, 0, 1.0]), base + np.array([0.2, 0, 0.7]) - t * np.array([1.0, 0, 0])])
    return np.asarray(rep.window_features(jnp.asarray(pos, jnp.float32), None)[0])


def test_masked_loss_ignores_masked_features_and_frames():
    x = _window()[None]  # [1, 2, F, 262]
    stats = rep.compute_norm_stats(np.concatenate([_window(s) for s in range(4)]))
    target = rep.normalize(jnp.asarray(x), stats)
    t = jnp.array([10])
    noise = jax.random.normal(jax.random.PRNGKey(0), target.shape)
    # Differences only on the rotation slice: masked -> every term 0; unmasked -> MSE > 0.
    rot_only = jnp.zeros_like(target).at[..., rep.ROTATIONS].set(noise[..., rep.ROTATIONS])
    fe = jnp.asarray(sbu.FEATURE_VALID)
    masked = jax.jit(diffusion_loss)(target + rot_only, target, t, stats, feature_mask=fe)
    plain = jax.jit(diffusion_loss)(target + rot_only, target, t, stats)
    assert float(masked.mse) == 0.0 and float(masked.total) < 1e-6
    assert float(plain.mse) > 0.01
    # Differences only on frames marked invalid: every term 0 under the frame mask.
    frames = target.shape[2]
    valid = jnp.zeros((1, frames)).at[:, : frames // 2].set(1.0)
    late = noise * (jnp.arange(frames) >= frames // 2)[None, None, :, None]
    m = loss_mask(valid, fe)
    assert m.shape == (1, 1, frames, 262)
    terms = jax.jit(diffusion_loss)(target + late, target, t, stats, feature_mask=m)
    for name, value in terms._asdict().items():
        assert abs(float(value)) < 1e-6, name
    unmasked = diffusion_loss(target + late, target, t, stats)
    assert float(unmasked.velocity) > 0 and float(unmasked.relative_facing) >= 0


def test_malformed_rows(tmp_path):
    good = ",".join(["1"] + ["0.5"] * 90)
    p = tmp_path / "skeleton_pos.txt"
    p.write_text(good + "\r\n" + ",".join(["2"] + ["0.5"] * 89) + "\r\n")
    with pytest.raises(ValueError, match=r"skeleton_pos.txt:2: expected 91 .* found 90"):
        sbu.read_skeleton_file(p)
    p.write_text(good + "\n" + ",".join(["2"] + ["0.5"] * 44 + ["abc"] + ["0.5"] * 45) + "\n")
    with pytest.raises(ValueError, match=r"skeleton_pos.txt:2: not a number: 'abc'"):
        sbu.read_skeleton_file(p)
    p.write_text(good + "\n" + ",".join(["5"] + ["0.5"] * 90) + "\n")
    with pytest.raises(ValueError, match="frame numbers jump from 1 to 5"):
        sbu.read_skeleton_file(p)
    p.write_text("\n")
    with pytest.raises(ValueError, match="no frames"):
        sbu.read_skeleton_file(p)
    with pytest.raises(ValueError, match="unknown SBU class"):
        sbu.find_sequences(tmp_path, classes=("99",))


def test_denormalize_and_resample():
    norm = np.array([[0.5, 0.5, 7.8125 / 10]])  # the image centre at 1 m depth
    np.testing.assert_allclose(sbu.denormalize_coordinates(norm), [[0.0, 0.0, 1.0]], atol=1e-9)
    pos = np.arange(4, dtype=np.float32)[None, :, None, None] * np.ones((1, 4, 1, 3), np.float32)
    out = sbu.resample_linear(pos)
    assert out.shape == (1, 7, 1, 3)
    np.testing.assert_allclose(out[0, :, 0, 0], np.arange(7) / 2)
