"""The seam-curve experiment end to end on a tiny model and real held-out windows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DUETS = REPO.parent / "shared" / "data" / "cmu_duets"


def test_kind_masks_observe_both_or_one_person():
    from experiments.seam_curve import kind_masks

    masks = kind_masks(3, 8, 5)
    both, persons = masks["both"]
    assert both.shape == (3, 2, 8, 1) and float(both.sum()) == 3 * 2 * 5 and persons.sum() == 6
    one, persons = masks["one"]
    np.testing.assert_array_equal(persons, [[1, 0], [0, 1], [1, 0]])
    np.testing.assert_array_equal(np.asarray(one)[1, :, :, 0].sum(axis=1), [0, 5])


def test_bad_settings_are_clear_errors():
    from experiments.seam_curve import SeamCurveConfig

    with pytest.raises(ValueError, match="--observed-frames 6 must be >= 2 \\+ --seam-half 8"):
        SeamCurveConfig(observed_frames=6)
    with pytest.raises(ValueError, match="--models"):
        SeamCurveConfig(models=())
    with pytest.raises(ValueError, match="--decodes must be some of"):
        SeamCurveConfig(decodes=("rotations",))


@pytest.mark.skipif(not DUETS.is_dir(), reason="../shared/data/cmu_duets not present")
def test_seam_curve_end_to_end(tmp_path, capsys):
    from denoiser_helpers import held_out_duets
    from test_pretrained import train_tiny

    from experiments import seam_curve

    duets = held_out_duets(tmp_path, DUETS)
    model = train_tiny(tmp_path / "run", window=16)
    out = tmp_path / "curve"
    argv = ["--models", model, "--out", str(out), "--windows", "4", "--ddim-steps", "2", "--observed-frames", "6",
            "--seam-half", "3", "--data", str(duets), "--cache", str(tmp_path / "cache")]
    seam_curve.main(argv)
    rows = json.loads((out / "seam_curve.json").read_text())["rows"]
    assert [(r["decode"], r["kind"], r["ddim_steps"], r["step"]) for r in rows] == [
        ("positions", "both", 2, 2), ("positions", "one", 2, 2), ("velocities", "both", 2, 2), ("velocities", "one", 2, 2)]
    for r in rows:
        for key in seam_curve.CSV_COLUMNS[5:]:
            assert np.isfinite(r[key]), key
        assert len(r["seam_jerk_window"]) == 7
        # Real held-out dancers continue themselves: a pelvis step of a few cm, a smooth seam.
        assert 0.002 < r["data_seam_jump_m"] < 0.05 and r["data_seam_jerk_peak"] < 4 * r["data_mean_jerk"]
        # An untrained model does not continue anything: decoded from its velocities the pelvis
        # starts where the prefix ends, but the motion stops (a seam jerk far above the data's).
        assert r["seam_jerk_peak"] > 3 * r["data_seam_jerk_peak"], (r["seam_jerk_peak"], r["data_seam_jerk_peak"])
    # Its position channel, read as predicted, does not start where the prefix ends; decoded, it does.
    jump = {(r["decode"], r["kind"]): r["seam_jump_m"] for r in rows}
    for kind in ("both", "one"):
        assert jump["positions", kind] > 3 * jump["velocities", kind], jump
    assert (out / "seam_curve.csv").read_text().splitlines()[0].startswith("model,step,ddim_steps,kind")
    capsys.readouterr()
    seam_curve.main(argv)  # measured already: skipped, the results kept
    assert "already measured" in capsys.readouterr().out
    assert len(json.loads((out / "seam_curve.json").read_text())["rows"]) == 4
    seam_curve.main(argv + ["--decodes", "positions"])  # a subset of what is there: nothing new
    assert "already measured" in capsys.readouterr().out
    # Each row records the foot lock its decode had; a velocities row measured with another lock
    # (here: one from before the lock existed, no key) is measured again, the positions rows are not.
    from mcia.diffusion.sampler import SamplerConfig

    assert {(r["decode"], r["decode_foot_lock"]) for r in rows} == {
        ("positions", 0.0), ("velocities", SamplerConfig().decode_foot_lock)}
    data = json.loads((out / "seam_curve.json").read_text())
    for r in data["rows"]:
        del r["decode_foot_lock"]
    (out / "seam_curve.json").write_text(json.dumps(data))
    seam_curve.main(argv)
    again = json.loads((out / "seam_curve.json").read_text())["rows"]
    assert sorted((r["decode"], r.get("decode_foot_lock")) for r in again) == [
        ("positions", None), ("positions", None),
        ("velocities", SamplerConfig().decode_foot_lock), ("velocities", SamplerConfig().decode_foot_lock)]
