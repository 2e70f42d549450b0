"""The windowed dataset and the data entry points, on a few real CMU pairs."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mcia import representation as rep
from mcia.data import bvh, cmu
from mcia.data.dataset import DatasetConfig, held_out_trials, motion_windows, prepare

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
DUETS = DATA / "cmu_duets"

pytestmark = pytest.mark.skipif(not DUETS.is_dir(), reason="../shared/data/cmu_duets not present")


def _link_pairs(tmp_path: Path, trials=("05", "10", "12")) -> Path:
    d = tmp_path / "duets"
    d.mkdir()
    for t in trials:
        for s in ("60", "61"):
            os.symlink(DUETS / f"{s}_{t}_scaled.bvh", d / f"{s}_{t}_scaled.bvh")
    return d


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ds")
    d = _link_pairs(tmp)
    config = DatasetConfig(bvh_dir=str(d), cache=str(tmp / "cache"), stride=10)
    dataset, path, rebuilt = prepare(config)
    return config, dataset, path, rebuilt


def test_windows_are_canonical_and_split_by_trial(small_dataset):
    _, dataset, _, rebuilt = small_dataset
    assert rebuilt
    assert dataset.meta["train_pairs"] == ["10"] and dataset.meta["test_pairs"] == ["05", "12"]
    assert dataset.train.shape[1:] == (2, 40, rep.FEATURE_DIM)
    assert dataset.meta["windows"] == len(dataset.train) + len(dataset.test)
    pos = np.asarray(rep.features_to_positions(dataset.train))  # [N, 2, 40, 22, 3]
    np.testing.assert_allclose(pos[:, 0, 0, 0, [0, 2]], 0.0, atol=1e-5)  # A's pelvis at the origin
    yaw = np.asarray(rep.facing_yaw(pos[:, 0, 0]))
    np.testing.assert_allclose(yaw, 0.0, atol=1e-4)  # A faces +Z
    # Heights untouched, floor at 0: the lowest foot joint sits near the floor.
    assert 0.0 <= np.percentile(pos[..., [7, 8, 10, 11], 1].min(axis=-1), 5) < 0.06


def test_partner_distance_preserved_by_canonicalisation(small_dataset):
    config, dataset, _, _ = small_dataset
    (motion,) = cmu.load_duets(config.bvh_dir, trials=["10"])
    windows, valid = motion_windows(motion, config.window, config.stride)
    assert valid.shape == windows.shape[:1] + (config.window,) and valid.min() == 1.0
    pos = np.asarray(rep.features_to_positions(windows))
    d_canon = np.linalg.norm(pos[:, 0, :, 0] - pos[:, 1, :, 0], axis=-1)  # [n, 40]
    starts = np.arange(len(windows)) * config.stride
    world = motion.positions[:, starts[:, None] + np.arange(config.window)[None]]  # [2, n, 40, 22, 3]
    d_world = np.linalg.norm(world[0, :, :, 0] - world[1, :, :, 0], axis=-1)
    np.testing.assert_allclose(d_canon, d_world, atol=1e-4)


def test_foot_contacts_on_real_data_are_sensible(small_dataset):
    _, dataset, _, _ = small_dataset
    contacts = dataset.train[..., rep.CONTACTS]
    assert set(np.unique(contacts)) <= {0.0, 1.0}
    any_contact = contacts.max(axis=-1).mean()
    assert 0.5 < any_contact < 0.999, any_contact  # dancers mostly have a planted foot
    assert 0.1 < contacts.mean() < 0.9


def test_velocities_consistent_with_positions(small_dataset):
    _, dataset, _, _ = small_dataset
    pos = np.asarray(rep.features_to_positions(dataset.train))
    vel = np.asarray(rep.features_to_velocities(dataset.train))
    np.testing.assert_allclose(vel[:, :, :-1], pos[:, :, 1:] - pos[:, :, :-1], atol=1e-5)


def test_cache_is_reused_and_rebuilt_when_a_source_changes(small_dataset, tmp_path):
    config, dataset, path, _ = small_dataset
    again, path2, rebuilt = prepare(config)
    assert not rebuilt and path2 == path
    np.testing.assert_array_equal(again.train, dataset.train)
    # A changed source file (a copy with one more trailing newline) gives another cache.
    d = tmp_path / "changed"
    shutil.copytree(config.bvh_dir, d, symlinks=False)
    with open(d / "60_10_scaled.bvh", "a") as f:
        f.write("\n")
    changed, path3, rebuilt3 = prepare(DatasetConfig(bvh_dir=str(d), cache=config.cache, stride=config.stride))
    assert rebuilt3 and path3 != path
    np.testing.assert_allclose(changed.train, dataset.train, atol=1e-6)


def test_held_out_trials_fallbacks():
    assert held_out_trials(["01", "05", "12"], ("05", "12")) == {"05", "12"}
    assert held_out_trials(["01", "02", "03", "04", "09"], ("05", "12")) == {"04", "09"}
    assert held_out_trials(["01"], ("05", "12")) == set()


def _run(module: str, *args: str, cwd=REPO):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


def test_prepare_data_prints_summary_json(tmp_path):
    d = _link_pairs(tmp_path, trials=("05", "12", "14"))
    r = _run("experiments.prepare_data", "--data", str(d), "--cache", str(tmp_path / "cache"), "--stride", "20")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    for key in ("pairs", "train_pairs", "test_pairs", "frames_per_person", "fps", "feature_dim", "windows",
                "median_partner_hip_distance_m"):
        assert key in summary
    assert summary["pairs"] == 3 and summary["fps"] == 30 and summary["feature_dim"] == 262
    assert 0.55 < summary["median_partner_hip_distance_m"] < 0.85


def test_prepare_data_on_an_empty_directory_fails_in_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    r = _run("experiments.prepare_data", "--bvh-dir", str(tmp_path / "empty"), "--out", str(tmp_path / "c"))
    assert r.returncode != 0
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "empty" in r.stderr


def test_prepare_data_names_a_bad_file(tmp_path):
    d = tmp_path / "bad"
    d.mkdir()
    os.symlink(DUETS / "61_10_scaled.bvh", d / "61_10_scaled.bvh")
    lines = (DUETS / "60_10_scaled.bvh").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("Frame Time")) + 1
    lines[start + 3] = lines[start + 3].replace(" ", " x ", 1)  # a non-numeric value on one row
    (d / "60_10_scaled.bvh").write_text("\n".join(lines) + "\n")
    r = _run("experiments.prepare_data", "--bvh-dir", str(d), "--out", str(tmp_path / "c"))
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert f"60_10_scaled.bvh:{start + 4}" in r.stderr, r.stderr


def test_preview_writes_animation_keyframes_and_bvh_that_reads_back(tmp_path):
    out = tmp_path / "preview"
    r = _run("experiments.preview", "--bvh-dir", str(DUETS), "--pair", "10", "--seconds", "1", "--out", str(out))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert Path(summary["animation"]).stat().st_size > 0
    assert Path(summary["keyframes"]).stat().st_size > 0
    (motion,) = cmu.load_duets(DUETS, trials=["10"])
    from mcia.data.skeleton import SMPL_JOINT_NAMES

    for person, path in enumerate(summary["bvh"]):
        data = bvh.read_bvh(path)
        positions, _ = bvh.forward_kinematics(data.skeleton, data.motion)
        order = [data.skeleton.names.index(n) for n in SMPL_JOINT_NAMES]
        np.testing.assert_allclose(positions[:, order], motion.positions[person, :30], atol=1e-4)
