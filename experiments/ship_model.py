"""Ship a trained two-character model as the built-in default (float16, with its record).

    python -m experiments.ship_model --run runs/salsa_w256 [--out mcia/assets/salsa]

Reads ``RUN/model.msgpack`` (EMA parameters) and ``RUN/log.csv``, adds what later stages need
(the data's seam jerk energy, the sigma^2 of the planner's smoothness reward) and the training
record (command, steps, final losses, SHA-256 of the source files), writes
``OUT/model.msgpack``, ``OUT/TRAINING.md`` and ``OUT/reference.npz`` (the data's reference
statistics for the tables: mean jerk, FID Gaussians, capsule radii; see
``mcia.evaluation.reference``). With ``--seam-curve out/seam_curve/seam_curve.json`` (what
``experiments.seam_curve`` wrote for the run's checkpoints), TRAINING.md also gets the curve of
the seam metrics against training step.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

from mcia.cli import command_flags, parse_config, run_main
from mcia.data.dataset import prepare
from mcia.diffusion import pretrained
from mcia.diffusion.sampler import SamplerConfig
from mcia.diffusion.schedule import SOLVERS
from mcia.diffusion.train import train_config_from_meta
from mcia.evaluation import reference as REF
from mcia.interaction.env import data_seam_sigma2
from mcia.interaction.space import SpaceConfig

MAX_BYTES = 20 * 1024 * 1024


@dataclasses.dataclass(frozen=True)
class ShipConfig:
    run: str = "runs/salsa_w256"  # the training run's directory
    out: str = str(pretrained.DEFAULT_MODEL_PATH.parent)  # where the shipped model goes
    # experiments.seam_curve's seam_curve.json; its rows of models in the run's directory go into
    # TRAINING.md ("" = none)
    seam_curve: str = ""
    # The solver the model recommends (meta "sampler"): what SamplerConfig.solver "auto", the
    # default, samples it with. "" = none recorded (DPM-Solver++(2M); DDIM for a distilled student).
    solver: str = ""

    def __post_init__(self):
        if self.solver not in ("",) + SOLVERS:
            raise ValueError(f"--solver must be one of {SOLVERS} (or empty), got {self.solver!r}")


SEAM_COLUMNS = (("seam_jump_m", "pelvis seam jump (m)", 3), ("seam_jerk_peak", "seam jerk peak", 3),
                ("joint_speed_m", "joint speed (m/frame)", 4), ("foot_skating", "foot skating", 4),
                ("median_partner_hip_distance_m", "partner hip (m)", 2), ("penetration_share", "penetration", 3),
                ("fid_k", "FID_k", 1), ("fid_g", "FID_g", 1))


def seam_curve_table(path: Path, run: Path, steps: int | None = None) -> str:
    """A markdown table of the seam-curve rows (``experiments.seam_curve``) of the models that lie
    in ``run`` (its checkpoints), at ``steps`` DDIM steps (default: the sampler's; a distilled
    student's own count), with the data's values."""
    from experiments.seam_curve import LEGACY_DECODE

    if not path.is_file():
        raise FileNotFoundError(f"--seam-curve {path}: no such file (experiments.seam_curve writes it)")
    steps = SamplerConfig().num_steps if steps is None else steps
    rows = [r for r in json.loads(path.read_text())["rows"]
            if Path(r["model"]).resolve().parent == run.resolve() and r["ddim_steps"] == steps and r["step"] is not None]
    if not rows:
        raise ValueError(f"--seam-curve {path}: no rows of models in {run} at {steps} DDIM steps")
    rows.sort(key=lambda r: (r.get("decode", LEGACY_DECODE) != "velocities", r["kind"], r["step"]))
    head = "| decode | kind | step | " + " | ".join(name for _, name, _ in SEAM_COLUMNS) + " |"
    lines = [head, "|" + "---|" * (3 + len(SEAM_COLUMNS))]
    for r in rows:
        lines.append(f"| {r.get('decode', LEGACY_DECODE)} | {r['kind']} | {r['step']} | "
                     + " | ".join(f"{r[k]:.{d}f}" for k, _, d in SEAM_COLUMNS) + " |")
    data = {k: rows[0].get(f"data_{k}") for k, _, _ in SEAM_COLUMNS}
    lines.append("| data | held-out | – | " + " | ".join("" if data[k] is None else f"{data[k]:.{d}f}" for k, _, d in SEAM_COLUMNS)
                 + " |")
    return (f"\nSeam metrics against training step (`python -m experiments.seam_curve`, {rows[0].get('windows')} held-out "
            f"windows, {steps} DDIM steps, no blending; \"velocities\" is how scenes read a clip, \"positions\" the "
            f"network's position channel as predicted; the data's mean jerk is {rows[0]['data_mean_jerk']:.3f}):\n\n"
            + "\n".join(lines) + "\n")


def check_base_is_another_run(base_meta: dict, train_config: dict) -> None:
    """A fine-tuned run records the model it started from (``--init-from``, read from that file's
    metadata). Shipping over that very file and shipping again would record the run as its own
    base: refuse, naming the file."""
    base_tc = base_meta.get("train_config", {})
    if base_tc and base_tc.get("out") == train_config.get("out") and base_meta.get("step") == train_config.get("steps"):
        raise ValueError(f"--init-from {train_config['init_from']}: that file is already this run's shipped model "
                         f"(step {base_meta.get('step')}, out {base_tc.get('out')}), not the model it started from; "
                         "re-shipping would record the run as its own base. Keep the shipped TRAINING.md, or restore "
                         "the base model at that path first")


def training_command(train_config: dict) -> str:
    """The command line that reproduces a run (non-default flags only) from its recorded config."""
    return " ".join(["python -m experiments.train_diffusion"] + command_flags(train_config_from_meta(train_config)))


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(ShipConfig, argv, description=__doc__)
    run = Path(config.run)
    model = pretrained.load_model(run / "model.msgpack")
    # before anything is written; a student's curve is at the step count it was distilled for
    seams = seam_curve_table(Path(config.seam_curve), run, pretrained.distilled_steps(model)) if config.seam_curve else ""
    meta = model.meta
    tc = meta["train_config"]
    with open(run / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    last = rows[-1]
    vals = [r for r in rows if r["val_loss"]]
    dataset, _, _ = prepare(dataclasses.replace(train_config_from_meta(tc).data,
                                                test_trials=tuple(meta["data"]["test_pairs"])))
    # A fine-tuned run: record what it started from (that file may be the one overwritten here).
    base_lines = ""
    if tc.get("init_from"):
        base = pretrained.load_model(tc["init_from"]).meta
        check_base_is_another_run(base, tc)
        base_cmd = base.get("training_command") or training_command(base.get("train_config", {}))
        base_lines = (f"\nstarting from the model (`{tc['init_from']}`, {base.get('steps', base.get('step'))} steps) "
                      f"trained with\n\n    {base_cmd}\n\n{base.get('base_model', '')}").rstrip() + "\n"
    distill_line = ""
    if tc.get("distill_from"):  # a distilled student: record its teacher and the grid it was distilled for
        teacher = pretrained.load_model(tc["distill_from"]).meta
        teacher_cmd = teacher.get("training_command") or training_command(teacher.get("train_config", {}))
        base_lines += (f"\ndistilled (`mcia/diffusion/distill.py`) from the teacher `{tc['distill_from']}` "
                       f"({teacher.get('steps', teacher.get('step'))} steps), trained with\n\n    {teacher_cmd}\n\n"
                       f"{teacher.get('base_model', '')}").rstrip() + "\n"
        distill_line = (f"- sampler distillation: sampled at {tc['distill_steps']} DDIM steps (`--ddim-steps "
                        f"{tc['distill_steps']}`), each trained to take the teacher's {tc['distill_substeps']} "
                        "DDIM steps with inpainting\n")
    solver_line = (f"- recommended solver: {config.solver} (what `--ddim-solver auto`, the default, samples it with)\n"
                   if config.solver else "")
    seam = SpaceConfig().observed
    sigma2 = data_seam_sigma2(dataset.train, seam)
    record = {
        "training_command": training_command(tc),
        "steps": int(meta["step"]),
        "final_train_loss": float(last["loss"]),
        "final_val_loss": float(vals[-1]["val_loss"]) if vals else None,
        "final_val_mse": float(vals[-1]["val_mse"]) if vals else None,
        "train_seconds": float(last["seconds"]),
        "source_sha256": meta["data"]["source_sha256"],
        "held_out_pairs": meta["data"]["test_pairs"],
        "data_seam_jerk_energy": sigma2,
        "seam_frame": seam,
        "base_model": base_lines.strip(),
        "prefix_prob": tc.get("prefix_prob", 0.0),
        **({"sampler": {"solver": config.solver}} if config.solver else {}),
    }
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    path = pretrained.save_model_file(out / "model.msgpack", model, record)
    size = path.stat().st_size
    if size > MAX_BYTES:
        raise ValueError(f"{path}: {size / 1e6:.1f} MB is over the 20 MB a shipped model may have")
    curve = "\n".join(f"| {r['step']} | {float(r['val_loss']):.4f} | {float(r['val_mse']):.4f} |" for r in vals)
    source = meta["data"].get("source", "bvh_pairs")
    title = ("SBU Kinect fighting: kicking, pushing, punching; research use only, cite Yun et al., "
             "CVPR Workshops (HAU3D) 2012" if source == "sbu_kinect" else "CMU salsa duets")
    (out / "TRAINING.md").write_text(f"""# A shipped two-character model ({title})

Trained with

    {record['training_command']}
{base_lines}
(resumable: the same command continues from `runs/.../checkpoint.msgpack`), then shipped with

    python -m experiments.ship_model --run {config.run}{f" --seam-curve {config.seam_curve}" if config.seam_curve else ""}{f" --solver {config.solver}" if config.solver else ""}

- model: {json.dumps(dataclasses.asdict(model.config))}
- motion types: {list(model.motion_types)} (null type for classifier-free guidance: {model.null_motion_type})
- steps: {record['steps']} (batch {tc['batch_size']}, AdamW lr {tc['lr']}, warm-up {tc['warmup_steps']},
  cosine decay, weight decay {tc['weight_decay']}, clip {tc['grad_clip']}, EMA {tc['ema_decay']})
- final train loss {record['final_train_loss']:.4f}, validation loss {record['final_val_loss']:.4f}
  (validation MSE {record['final_val_mse']:.4f}) on held-out pairs {record['held_out_pairs']}
- training time: {record['train_seconds'] / 60:.0f} min on the 2-core CPU
- parameters stored as float16 ({size / 1e6:.1f} MB); normalisation statistics float32
- data seam jerk energy (sigma^2 of the planner's r_smooth): {sigma2:.2f}
- observed-prefix conditioning: {record['prefix_prob']} of the samples had their first
  {tc.get('prefix_frames', 10)} frames clean in the input (what inpainting with clean observed frames needs)
{distill_line}{solver_line}
Validation loss (EMA parameters) over training:

| step | validation loss | validation MSE |
|---|---|---|
{curve}
{seams}
Source files (SHA-256):

""" + "\n".join(f"    {v}  {k}" for k, v in sorted(record["source_sha256"].items())) + "\n")
    # The tables' reference statistics beside the model, so they rebuild without the data.
    reference = REF.write_reference(path, pretrained.load_model(path), SpaceConfig().new, "",
                                    train_config_from_meta(tc).data.cache)
    summary = {"path": str(path), "bytes": size, "reference": str(reference),
               **{k: v for k, v in record.items() if k != "source_sha256"}}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    run_main(main)
