"""InterHuman's layout through the dataset and the commands, on files written in InterHuman's format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from experiments import prepare_data
from mcia.data import dataset as D
from mcia.data import export, interhuman
from mcia.data.skeleton import NUM_JOINTS, SMPL_PARENTS


def rodrigues(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    K = np.zeros(axis.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    return np.eye(3) + np.sin(angle)[..., None, None] * K + (1 - np.cos(angle))[..., None, None] * K @ K


def person(frames: int, x: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A swaying T-pose body: positions ``[F, 22, 3]`` (y-up) and local rotations ``[F, 22, 3, 3]``."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(NUM_JOINTS, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    t = np.arange(frames)[:, None] / 30.0
    local = rodrigues(np.broadcast_to(axis, (frames, NUM_JOINTS, 3)), 0.3 * np.sin(2 * np.pi * 0.7 * t + rng.uniform(0, 6, NUM_JOINTS)))
    world = np.empty_like(local)
    positions = np.zeros((frames, NUM_JOINTS, 3))
    positions[:, 0] = [x, 1.0, 0.0]
    positions[:, 0, 2] += 0.2 * np.sin(t[:, 0])
    offsets = export.REST_DIRECTIONS * 0.2
    for j in range(NUM_JOINTS):
        p = SMPL_PARENTS[j]
        world[:, j] = local[:, j] if p < 0 else world[:, p] @ local[:, j]
        if p >= 0:
            positions[:, j] = positions[:, p] + world[:, p] @ offsets[j]
    return positions, local


def interhuman_rows(positions: np.ndarray, local: np.ndarray) -> np.ndarray:
    """InterHuman's ``[F, 492]``: 62 joints x 3 (z-up; hands at the wrists), 6D of joints 1..21, hands' 6D."""
    frames = len(positions)
    joints = np.concatenate([positions, np.repeat(positions[:, 20:22], 20, axis=1)], axis=1)  # [F, 62, 3]
    z_up = joints @ interhuman.Z_UP_TO_Y_UP  # inverse of new = Z @ old
    six = interhuman.matrix_to_rotation_6d(local[:, 1:])
    hands = np.tile([1.0, 0, 0, 0, 1.0, 0], (frames, 30))
    return np.concatenate([z_up.reshape(frames, -1), six.reshape(frames, -1), hands], axis=1).astype(np.float32)


def write_interhuman(root: Path, clips: dict[str, int]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``<root>/motions_processed/person{1,2}/<name>.npy``, ``<root>/test.txt`` (the last clip) and
    ``<root>/ignore_list.txt`` (a clip ``9999`` written but to be skipped)."""
    written = {}
    for k, (name, frames) in enumerate(clips.items()):
        pair = [person(frames, -0.5, 2 * k), person(frames, 0.5, 2 * k + 1)]
        for who, (pos, rot) in enumerate(pair, start=1):
            folder = root / "motions_processed" / f"person{who}"
            folder.mkdir(parents=True, exist_ok=True)
            np.save(folder / f"{name}.npy", interhuman_rows(pos, rot))
        written[name] = pair
    (root / "test.txt").write_text(list(clips)[-1] + "\n")
    for who in (1, 2):  # a clip InterHuman's ignore list names: never loaded
        np.save(root / "motions_processed" / f"person{who}" / "9999.npy", np.zeros((3, 5), np.float32))
    (root / "ignore_list.txt").write_text("9999\n")
    return written


def test_interhuman_layout_is_detected_and_windowed(tmp_path):
    root = tmp_path / "interhuman"
    written = write_interhuman(root, {"1001": 60, "1002": 55, "1003": 70, "1004": 50})
    config = D.DatasetConfig(bvh_dir=str(root), cache=str(tmp_path / "cache"))
    data, path, rebuilt = D.prepare(config)
    assert rebuilt and path.name.startswith("interhuman_")
    assert data.meta["source"] == "interhuman" and data.meta["pairs"] == 4
    assert data.meta["test_pairs"] == ["1004"] and data.meta["train_pairs"] == ["1001", "1002", "1003"]
    starts = lambda f: len(D.window_starts(f, config.window, config.stride))  # noqa: E731
    assert data.train.shape == (starts(60) + starts(55) + starts(70), 2, config.window, 262)
    assert data.test.shape[0] == starts(50)
    # The rotation features are InterHuman's 6D of joints 1..21 as written (local, so canonicalisation keeps them).
    first = data.train[0, 0, 0, 132:258].reshape(21, 6)
    pos, rot = written["1001"][0]
    np.testing.assert_allclose(first, interhuman.matrix_to_rotation_6d(rot[0, 1:]), atol=1e-5)
    assert data.feature_valid.min() == 1.0
    again, _, rebuilt = D.prepare(config)
    assert not rebuilt and again.meta == data.meta
    (root / "motions_processed" / "person2" / "1002.npy").unlink()
    with pytest.raises(ValueError, match="1002.npy: missing partner file"):
        D.prepare(config)


def test_prepare_data_command_reads_interhuman(tmp_path, capsys):
    root = tmp_path / "ih"
    write_interhuman(root, {"7": 45, "8": 45})
    summary = prepare_data.main(["--data", str(root), "--cache", str(tmp_path / "cache")])
    assert summary["source"] == "interhuman" and summary["test_pairs"] == ["8"]
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["pairs"] == 2


def test_train_diffusion_command_trains_on_interhuman(tmp_path, capsys):
    """Two steps of a tiny model: the training command reads InterHuman through --data."""
    from experiments import train_diffusion

    root = tmp_path / "ih"
    write_interhuman(root, {"1": 50, "2": 50, "3": 50})
    record = train_diffusion.main(["--data", str(root), "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "run"),
                                   "--train-steps", "2", "--width", "32", "--blocks", "1", "--heads", "2", "--ffn", "64",
                                   "--batch-size", "4", "--val-every", "2", "--ckpt-every", "2", "--val-windows", "2"])
    assert record["steps"] == 2 and np.isfinite(record["final_loss"]) and np.isfinite(record["final_val_loss"])
    assert "held-out pairs ['3']" in capsys.readouterr().out
