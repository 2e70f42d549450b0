"""The shipped model's record: the seam-curve table of TRAINING.md (experiments.ship_model)."""

import json

import pytest

from experiments.ship_model import seam_curve_table


def _row(model, step, decode, kind="both", ddim=20, jump=0.05):
    row = {"model": str(model), "step": step, "ddim_steps": ddim, "kind": kind, "windows": 64,
           "seam_jump_m": jump, "seam_jerk_peak": 0.06, "joint_speed_m": 0.01, "foot_skating": 0.012,
           "median_partner_hip_distance_m": 0.71, "penetration_share": 0.01, "fid_k": 80.0, "fid_g": 5.0,
           "data_mean_jerk": 0.031, **{f"data_{k}": 0.5 for k in ("seam_jump_m", "seam_jerk_peak", "joint_speed_m",
                                                                  "foot_skating", "median_partner_hip_distance_m",
                                                                  "penetration_share")}}
    if decode is not None:  # rows measured before the decode existed have none: positions
        row["decode"] = decode
    return row


def test_seam_curve_table_takes_the_runs_rows_at_the_default_steps(tmp_path):
    run, other = tmp_path / "run", tmp_path / "other"
    run.mkdir(), other.mkdir()
    rows = [_row(run / "model_b.msgpack", 4000, "velocities", jump=0.016),
            _row(run / "model_a.msgpack", 2500, "velocities", jump=0.015),
            _row(run / "model_a.msgpack", 2500, "positions", jump=0.090),
            _row(run / "model_0.msgpack", 250, None, jump=0.114),
            _row(run / "model_a.msgpack", 2500, "velocities", ddim=8),  # another DDIM count: left out
            _row(other / "model.msgpack", 1200, "velocities", jump=0.777)]  # another run: left out
    path = tmp_path / "seam_curve.json"
    path.write_text(json.dumps({"rows": rows}))
    table = seam_curve_table(path, run)
    body = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| decode")]
    assert [line.split(" | ")[:3] for line in body] == [
        ["| velocities", "both", "2500"], ["| velocities", "both", "4000"],
        ["| positions", "both", "250"], ["| positions", "both", "2500"], ["| data", "held-out", "–"]]
    assert "0.015" in body[0] and "0.114" in body[2] and "0.777" not in table
    with pytest.raises(ValueError, match="no rows of models in"):
        seam_curve_table(path, tmp_path / "elsewhere")
    student = seam_curve_table(path, run, steps=8)  # a student distilled for 8 steps: its rows only
    assert [line.split(" | ")[:3] for line in student.splitlines() if line.startswith("| velocities")] == [
        ["| velocities", "both", "2500"]]
    assert "8 DDIM steps" in student
    with pytest.raises(FileNotFoundError, match="no such file"):
        seam_curve_table(tmp_path / "missing.json", run)


def test_a_run_shipped_over_its_own_base_refuses_to_record_itself_as_base():
    from experiments.ship_model import check_base_is_another_run

    run = {"out": "runs/salsa_cont", "steps": 8000, "init_from": "mcia/assets/salsa/model.msgpack"}
    check_base_is_another_run({"step": 1200, "train_config": {"out": "runs/salsa_prefix", "steps": 1200}}, run)
    check_base_is_another_run({"step": 5000}, run)  # a base without a recorded config
    with pytest.raises(ValueError, match="already this run's shipped model"):
        check_base_is_another_run({"step": 8000, "train_config": {"out": "runs/salsa_cont", "steps": 8000}}, run)
