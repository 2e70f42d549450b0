"""Reference statistics: computed from real held-out windows, shipped, reloaded and checked."""

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from mcia import representation as rep
from mcia.evaluation import realism as R
from mcia.evaluation import reference as REF

DUETS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "cmu_duets"
pytestmark = pytest.mark.skipif(not DUETS.is_dir(), reason="../shared/data/cmu_duets not present")


@pytest.fixture(scope="module")
def windows():
    from mcia.data import cmu

    pair = cmu.load_pair(DUETS / "60_12_scaled.bvh", DUETS / "61_12_scaled.bvh")
    feats = np.asarray(rep.motion_to_features(jnp.asarray(pair.positions[:, :601]), None))  # [2, 600, 262]
    return np.stack([feats[:, i:i + 40] for i in range(0, 560, 10)])  # [56, 2, 40, 262]


def test_reference_round_trips_and_a_changed_statistic_is_named(windows, tmp_path):
    valid = np.ones(windows.shape[:1] + windows.shape[2:3])
    valid[0, -1] = 0  # a padded window is left out
    ref = REF.compute_reference(windows, valid, frames=30, source="test")
    assert int(ref["windows"]) == len(windows) - 1 and int(ref["frames"]) == 30
    assert 0 < float(ref["data_mean_jerk"]) < 0.2 and 0.3 < float(ref["data_partner_hip_distance_m"]) < 1.5
    assert ref["kinetic_cov"].shape == (R.KINETIC_DIM, R.KINETIC_DIM) and ref["bone_radii"].shape == (21,)
    path = REF.save_reference(tmp_path / REF.FILE_NAME, ref)
    assert path.stat().st_size < 1_000_000
    loaded = REF.load_reference(path)
    REF.check_reference(loaded, REF.compute_reference(windows, valid, frames=30))  # the same data: passes
    stats = REF.feature_stats(loaded)
    assert R.fid(stats["geometric"], stats["geometric"]) < 1e-4
    changed = dict(loaded, data_mean_jerk=loaded["data_mean_jerk"] * 1.1)
    with pytest.raises(ValueError, match="data_mean_jerk differs"):
        REF.check_reference(changed, ref)
    floor = "floor_FID_k"  # a floor FID is checked to 5e-2 of itself (a difference of traces), not 1e-3
    REF.check_reference(dict(loaded, **{floor: loaded[floor] * 1.03}), ref)
    with pytest.raises(ValueError, match=f"{floor} differs"):
        REF.check_reference(dict(loaded, **{floor: loaded[floor] * 1.10}), ref)


def test_missing_or_foreign_reference_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="no reference statistics.*experiments.reference_stats"):
        REF.load_reference(tmp_path / "none.npz")
    np.savez(tmp_path / "other.npz", format=np.int32(1))
    with pytest.raises(ValueError, match="missing"):
        REF.load_reference(tmp_path / "other.npz")


def test_without_the_data_the_shipped_file_is_used(windows, tmp_path):
    from mcia.diffusion import pretrained

    model = pretrained.load_model(pretrained.DEFAULT_MODEL_PATH)
    shipped = REF.compute_reference(windows, frames=30, source="shipped test")
    REF.save_reference(REF.reference_path(tmp_path / "model.msgpack"), shipped)
    ref, where = REF.reference_for(tmp_path / "model.msgpack", model, 30, data_dir=str(tmp_path / "absent"))
    assert "shipped" in where and float(ref["data_mean_jerk"]) == float(shipped["data_mean_jerk"])
    with pytest.raises(ValueError, match="30-frame windows, the clips have 20"):
        REF.reference_for(tmp_path / "model.msgpack", model, 20, data_dir=str(tmp_path / "absent"))
