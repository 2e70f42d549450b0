"""How well models continue an observed prefix: the seam, measured per model (a training curve).

    python -m experiments.seam_curve --models runs/x/model_*.msgpack mcia/assets/salsa/model.msgpack
                                     [--ddim-steps 20 8] [--decodes velocities positions]
                                     [--windows 64] [--out out/seam_curve]

For each model file, ``windows`` held-out windows of the model's own split (spread over the
held-out pairs or sets) are sampled with their first ``observed_frames`` frames given and no
seam blending, in two kinds, as a scene uses the model:

- ``both``: both persons observed (a pair that keeps dancing together);
- ``one``: one person observed (A in even windows, B in odd ones) beside a virtual partner
  (nothing of it observed).

Scored (``mcia.evaluation.seams``; the sample-quality experiment's window metrics): pelvis and
whole-body seam jump (median, m), the raw seam jerk peak (peak of the mean jerk curve around the
seam), partner hip distance, partner drift (the mean change of the partner hip distance from the
last observed to the last frame), penetration and foot skating on the generated frames, and FID_k,
FID_g, FID_i (``mcia.evaluation.realism``) of the generated frames (the seam is scored apart)
— each beside the data's value on the held-out windows at the same frames. Only persons with an
observed prefix count for the seam. Two diagnostics of where the jump comes from: the generated
motion's own pelvis step one frame later (``generated_step_m``) and the distance of the first
generated pelvis from the data's (``first_frame_to_data_m``); and how much the generated motion
moves at all (``joint_speed_m``: median per-frame displacement of every joint, m/frame).

Each is measured as the sampler reads its final window (``--decodes``, ``SamplerConfig.decode``):
``velocities`` (what scenes use: the joints move by the predicted velocities from the last
observed frame, so the pelvis jump is small by construction and the jerk peak, FID and skating
say how good the continuation is) and ``positions`` (the network's position channel as predicted:
its seam jump says whether the model itself has learned to continue).

Results are merged into ``out/seam_curve.json`` and ``out/seam_curve.csv`` (one row per model,
DDIM steps, decode and kind; each row records the foot lock its decode had,
``SamplerConfig.decode_foot_lock``; a model already measured with the same settings, lock included, is
skipped, so the command can be rerun as checkpoints arrive), with ``seam_curve.png``: the seam jump against training step
(one line per kind, DDIM steps and decode).
The same noise keys are used for every model, so the differences between checkpoints are the models'.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mcia import representation as rep
from mcia import viz
from mcia.cli import parse_config, run_main
from mcia.data.dataset import cache_field
from mcia.data.skeleton import PELVIS
from mcia.diffusion import pretrained
from mcia.diffusion.sampler import SamplerConfig
from mcia.diffusion.train import train_config_from_meta
from mcia.evaluation import motion_metrics as mm
from mcia.evaluation import realism, seams
from mcia.evaluation.held_out import held_out_windows, median_skeletons, window_metrics
from mcia.interaction.space import SpaceConfig

KINDS = ("both", "one")
DECODES = ("velocities", "positions")  # SamplerConfig.decode: what is used / the model's position channel as predicted
LEGACY_DECODE = "positions"  # rows measured before the decode existed carry no "decode" key
LEGACY_FOOT_LOCK = 0.0  # rows measured before SamplerConfig.decode_foot_lock existed carry no such key
CSV_COLUMNS = (
    "model", "step", "ddim_steps", "kind", "decode", "decode_foot_lock", "seam_jump_m", "seam_jump_body_m", "seam_jerk_peak", "generated_step_m",
    "first_frame_to_data_m", "joint_speed_m", "fid_k", "fid_g", "fid_i",
    "median_partner_hip_distance_m", "partner_drift_m", "penetration_share", "foot_skating",
    "data_seam_jump_m", "data_seam_jump_body_m", "data_seam_jerk_peak", "data_mean_jerk", "data_joint_speed_m",
    "data_median_partner_hip_distance_m", "data_partner_drift_m", "data_penetration_share", "data_foot_skating", "seconds",
)


@dataclass(frozen=True)
class SeamCurveConfig:
    """Mirrored one to one on the command line."""

    models: tuple[str, ...] = (str(pretrained.DEFAULT_MODEL_PATH),)
    ddim_steps: tuple[int, ...] = (SamplerConfig.num_steps, 8)
    # how the final window's positions are read (SamplerConfig.decode): "velocities" is what scenes
    # use; "positions" shows the network's position channel as predicted (the undecoded seam)
    decodes: tuple[str, ...] = DECODES
    windows: int = 64  # held-out windows of each kind
    observed_frames: int = SpaceConfig.observed  # H: the prefix given (the scene's observed clip)
    seam_half: int = seams.SEAM_HALF  # jerk entries each side of the seam's centre entry
    seed: int = 0  # the same noise for every model
    out: str = "out/seam_curve"
    # Source data; "" = the directory the model was trained on (its meta)
    data: str = dataclasses.field(default="", metadata={"aliases": ("bvh-dir",)})
    cache: str = cache_field()  # dataset cache directory
    motion_type: str | None = None  # None = the model's first motion type
    redo: bool = False  # re-measure models already in the results

    def __post_init__(self):
        if not self.models:
            raise ValueError("--models: give at least one model file")
        if self.windows < 2:
            raise ValueError(f"--windows must be >= 2, got {self.windows}")
        if not self.decodes or set(self.decodes) - set(DECODES):
            raise ValueError(f"--decodes must be some of {list(DECODES)}, got {list(self.decodes)}")
        if not self.ddim_steps or min(self.ddim_steps) < 1:
            raise ValueError(f"--ddim-steps must be >= 1, got {list(self.ddim_steps)}")
        if self.seam_half < 0 or self.observed_frames < 2 + self.seam_half:
            raise ValueError(f"--observed-frames {self.observed_frames} must be >= 2 + --seam-half "
                             f"{self.seam_half} >= 2 (the seam jerk window)")


def kind_masks(n: int, frames: int, h: int) -> dict:
    """Per kind: sampler mask ``[n, 2, F, 1]`` and the persons with a seam ``[n, 2]``."""
    prefix = (np.arange(frames) < h).astype(np.float32)[None, None, :, None]
    persons = {"both": np.ones((n, 2), np.float32),
               "one": np.stack([np.arange(n) % 2 == 0, np.arange(n) % 2 == 1], 1).astype(np.float32)}
    return {k: (jnp.asarray(p[:, :, None, None] * prefix), p) for k, p in persons.items()}


def generated_features(positions: np.ndarray, h: int) -> dict:
    """Realism features (kinetic, geometric, interaction) of the generated frames ``h:`` (the seam
    is scored on its own): ``[N, 2, F, 22, 3]`` -> ``{set: [rows, D]}``."""
    return jax.jit(realism.pair_window_features)(jnp.asarray(positions[:, :, h:]))


def joint_speed(positions: np.ndarray) -> np.ndarray:
    """Per-frame 3-D displacement of every joint: ``[..., F, 22, 3] -> [..., F - 1, 22]`` m/frame."""
    return np.linalg.norm(np.diff(positions, axis=-3), axis=-1)


def data_reference(test: np.ndarray, h: int, half: int) -> dict:
    """The data's values at the same frames, on every held-out window ``[M, 2, F, 262]``."""
    positions = np.asarray(rep.features_to_positions(jnp.asarray(test)))
    references = jnp.asarray(median_skeletons(positions))
    quality = window_metrics(jnp.asarray(positions), references, h)
    return {
        "positions": positions,
        "references": references,
        "features": {k: realism.gaussian_stats(v) for k, v in generated_features(positions, h).items()},
        "seam": seams.summarize(seams.seam_scores(jnp.asarray(positions), h, half)),
        "mean_jerk": float(jnp.mean(mm.jerk_curve(jnp.asarray(positions)))),
        "joint_speed_m": float(np.median(joint_speed(positions[:, :, h:]))),
        "quality": {k: float(quality[k]) for k in ("median_partner_hip_distance_m", "partner_drift_m",
                                                   "penetration_share", "foot_skating")},
    }


def measure_model(path: str, config: SeamCurveConfig, cache: dict,
                  todo: tuple[tuple[int, str], ...] | None = None) -> list[dict]:
    """Rows (one per DDIM steps, decode and kind) for one model file; ``todo``: the (DDIM steps,
    decode) settings to measure (None: all of ``config``'s); ``cache`` keeps the held-out data per
    split between models."""
    todo = settings(config) if todo is None else todo
    model = pretrained.load_model(path)
    meta = model.meta
    motion_type = pretrained.motion_type_index(model, config.motion_type or model.motion_types[0])
    split_key = repr((train_config_from_meta(meta.get("train_config", {})).data, meta.get("data", {}).get("test_pairs")))
    if split_key not in cache:
        test, info = held_out_windows(meta, config.data, config.cache)
        cache[split_key] = (test, info, data_reference(test, config.observed_frames, config.seam_half))
    test, info, data = cache[split_key]
    n, h, frames = config.windows, config.observed_frames, test.shape[2]
    if frames > model.config.max_frames:
        raise ValueError(f"{path}: held-out windows of {frames} frames exceed the model's max_frames {model.config.max_frames}")
    chosen = np.linspace(0, len(test) - 1, n).round().astype(int)
    observed = rep.normalize(jnp.asarray(test[chosen]), model.stats)
    keys = jax.random.split(jax.random.PRNGKey(config.seed), n)
    rows = []
    for steps, decode in todo:
        # raw seams (sample_batch blends nothing), the model's own solver
        sampler = pretrained.resolve_sampler(model, SamplerConfig(num_steps=steps, decode=decode))
        for kind, (mask, persons) in kind_masks(n, frames, h).items():
            t0 = time.time()
            x0 = jax.block_until_ready(pretrained.sample_batch(model, keys, observed, mask, motion_type, sampler))
            positions = np.asarray(rep.features_to_positions(rep.denormalize(x0, model.stats)))
            mm.check_finite(positions, f"{path}: {kind} samples")
            seam = seams.summarize(seams.seam_scores(jnp.asarray(positions), h, config.seam_half), weight=persons)
            quality = window_metrics(jnp.asarray(positions), data["references"], h)
            # Is the jump the seam's alone? The generated motion's own next step, and how far its
            # first frame lies from the data's (the futures barely diverge in one frame).
            chosen_positions = data["positions"][chosen]
            own_step = np.asarray(seams.pelvis_seam_jump(jnp.asarray(positions), h + 1))
            to_truth = np.linalg.norm(positions[:, :, h, PELVIS] - chosen_positions[:, :, h, PELVIS], axis=-1)
            on = persons > 0
            speed = float(np.median(joint_speed(positions[:, :, h:])))
            fids = {f"fid_{k[0]}": round(realism.fid(realism.gaussian_stats(v), data["features"][k]), 4)
                    for k, v in generated_features(positions, h).items()}  # fid_k, fid_g, fid_i
            row = {
                "model": str(path), "step": meta.get("step"), "ddim_steps": steps, "kind": kind, "decode": decode,
                "decode_foot_lock": foot_lock(decode),
                "windows": n, "seed": config.seed, "observed_frames": h, "seam_half": config.seam_half,
                **{k: round(v, 6) for k, v in seam.items() if isinstance(v, float)},
                "seam_jerk_peak_offset": seam["seam_jerk_peak_offset"],
                "generated_step_m": round(float(np.median(own_step[on])), 6),
                "first_frame_to_data_m": round(float(np.median(to_truth[on])), 6),
                "joint_speed_m": round(speed, 6),
                "seam_jerk_window": seam["seam_jerk_window"],
                **fids,
                **{k: round(float(quality[k]), 6) for k in data["quality"]},
                **{f"data_{k}": round(v, 6) for k, v in data["seam"].items() if isinstance(v, float)},
                "data_mean_jerk": round(data["mean_jerk"], 6),
                "data_joint_speed_m": round(data["joint_speed_m"], 6),
                **{f"data_{k}": round(v, 6) for k, v in data["quality"].items()},
                "data_windows": info["test_windows"],
                "seconds": round(time.time() - t0, 1),
            }
            print(f"{Path(path).name} step {row['step']} ddim {steps} {kind} {decode}: seam jump {row['seam_jump_m']:.3f} m "
                  f"(body {row['seam_jump_body_m']:.3f}; data {row['data_seam_jump_m']:.3f}; own next step "
                  f"{row['generated_step_m']:.3f}; to data {row['first_frame_to_data_m']:.3f}), joint speed "
                  f"{row['joint_speed_m']:.4f} (data {row['data_joint_speed_m']:.4f}), jerk peak "
                  f"{row['seam_jerk_peak']:.3f} (data {row['data_seam_jerk_peak']:.3f}, mean {row['data_mean_jerk']:.3f}), "
                  f"FID_k {row['fid_k']:.2f} FID_g {row['fid_g']:.2f}, partner {row['median_partner_hip_distance_m']:.2f} m "
                  f"(data {row['data_median_partner_hip_distance_m']:.2f}), pen {row['penetration_share']:.3f}, "
                  f"skate {row['foot_skating']:.4f} (data {row['data_foot_skating']:.4f}) [{row['seconds']} s]", flush=True)
            rows.append(row)
    return rows


def settings(config: SeamCurveConfig) -> tuple[tuple[int, str], ...]:
    """Every (DDIM steps, decode) the config asks for, per model."""
    return tuple((s, d) for s in config.ddim_steps for d in config.decodes)


def row_setting(row: dict) -> tuple[str, int, str]:
    """(model, DDIM steps, decode) of a result row."""
    return row["model"], row["ddim_steps"], row["decode"]


def foot_lock(decode: str) -> float:
    """The foot lock a window read with ``decode`` gets from the sampler's defaults (it only acts
    when the velocities are integrated)."""
    return SamplerConfig().decode_foot_lock if decode == "velocities" else 0.0


def _same_settings(row: dict, config: SeamCurveConfig) -> bool:
    settings = ("windows", "seed", "observed_frames", "seam_half")
    return (all(row.get(k) == getattr(config, k) for k in settings)
            and row.get("decode_foot_lock", LEGACY_FOOT_LOCK) == foot_lock(row["decode"]))


def write_results(out: Path, rows: list[dict], config: SeamCurveConfig) -> list[str]:
    """``seam_curve.json`` (every row), ``seam_curve.csv`` (the scalar columns), ``seam_curve.png``
    (the rows measured with ``config``'s settings)."""
    rows = sorted(rows, key=lambda r: (r["decode"], r["kind"], r["ddim_steps"],
                                       r["step"] if r["step"] is not None else -1, r["model"]))
    (out / "seam_curve.json").write_text(json.dumps({"rows": rows}, indent=1))
    with open(out / "seam_curve.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    files = [str(out / "seam_curve.json"), str(out / "seam_curve.csv")]
    rows = [r for r in rows if _same_settings(r, config)]
    # One curve per run (the models' directory): steps of different runs do not share an axis origin.
    runs = {}
    for r in rows:
        if r["step"] is not None:
            runs.setdefault(str(Path(r["model"]).parent), set()).add(r["step"])
    curves = {run: sorted(s) for run, s in runs.items() if len(s) >= 2}
    if curves:
        steps = sorted(set().union(*curves.values()))
        table = {"step": np.asarray(steps, float)}
        for run in curves:
            for decode in config.decodes:
                for kind in KINDS:
                    for ddim in sorted({r["ddim_steps"] for r in rows}):
                        by_step = {r["step"]: r["seam_jump_m"] for r in rows if str(Path(r["model"]).parent) == run
                                   and r["kind"] == kind and r["ddim_steps"] == ddim
                                   and r["decode"] == decode}
                        name = f"{kind}, {ddim} DDIM steps, {decode}"
                        if len(curves) > 1:
                            name = f"{Path(run).name}: {name}"
                        if by_step:
                            table[name] = np.asarray([by_step.get(s, np.nan) for s in steps], float)
        table["data"] = np.full(len(steps), rows[0]["data_seam_jump_m"])
        files.append(str(viz.plot_curves(table, out / "seam_curve.png", "step", [k for k in table if k != "step"],
                                         title="pelvis seam jump (median, no blending)", xlabel="training step of the run",
                                         ylabel="m")))
    return files


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(SeamCurveConfig, argv, description=__doc__)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    previous = out / "seam_curve.json"
    rows = json.loads(previous.read_text())["rows"] if previous.is_file() else []
    rows = [{"decode": LEGACY_DECODE, **r} for r in rows]  # rows from before the decode existed
    wanted = {(str(m), s, d) for m in config.models for s, d in settings(config)}
    done = {row_setting(r) for r in rows if _same_settings(r, config)}
    if config.redo:
        rows = [r for r in rows if row_setting(r) not in wanted]
        done = set()
    cache: dict = {}
    for path in config.models:
        todo = tuple((s, d) for s, d in settings(config) if (str(path), s, d) not in done)
        if not todo:
            print(f"{path}: already measured (--redo to measure again)")
            continue
        rows = [r for r in rows if row_setting(r) not in {(str(path), s, d) for s, d in todo}]
        rows += measure_model(str(path), config, cache, todo)
        write_results(out, rows, config)  # after every model: a long run keeps what it measured
    files = write_results(out, rows, config)
    summary = {"rows": len(rows), "files": files,
               "measured": [{k: r[k] for k in ("model", "step", "ddim_steps", "decode", "kind", "seam_jump_m",
                                               "seam_jerk_peak")}
                            for r in rows if row_setting(r) in wanted]}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    run_main(main)
