"""Sample quality of the two-character model against held-out data.

    python -m experiments.sample_quality [--model runs/x/model.msgpack] [--out out/sample_quality]
                                         [--samples 64] [--ddim-steps 20] [--cfg-scale 1] [--seed 0]

Draws ``samples`` two-person windows unconditionally (nothing observed) and ``samples``
inpainted ones (the first ``observed_frames`` frames of held-out test windows given, the rest
generated), each kind in ONE jitted, vmapped call of the DDIM sampler, in the canonical frame.
Compares them with the held-out windows of the model's own split (its training meta names the
held-out pairs; window length and stride too): foot skating (m/frame, feet in contact by
height), bone-length error (against the nearer of the two dancers' median held-out skeletons;
the lead and the follow have different sizes and the model may draw either as person A),
penetration share (partner hip distance < 0.2 m), partner hip distance (median, histogram),
mean jerk (FlowMDM's), partner drift (the mean change of the partner hip distance over the
generated frames, from the last observed frame; the data's over the same frames: a model whose
continuations bring partners closer, clip after clip, shows it here). Inpainted windows are scored on their generated frames (with the frames
before them that jerk and skating need at the seam); unconditional windows and data windows on
every frame. The seam of the inpainted windows (no blending): median pelvis and whole-body jump
from the last observed to the first generated frame and the raw seam jerk peak
(``seam_jump_m``, ``seam_jump_body_m``, ``seam_jerk_peak``; the data's at the same frame as
``data_seam_*``). ``goals``: each goal of :class:`GoalTargets` with its value, target and
whether it is met, and ``all``.

Writes to ``out``: ``quality.json``, ``hip_distance.png``, ``samples_unconditional.gif``,
``samples_inpainted.gif`` (a few samples side by side, 3 m apart), ``keyframes_*.png``.
Prints, last, one JSON line (unprefixed keys: unconditional samples; ``inpainted_``, ``data_``).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from mcia import representation as rep
from mcia import viz
from mcia.cli import parse_config, run_main, recorded
from mcia.data.dataset import cache_field
from mcia.diffusion import pretrained
from mcia.diffusion.sampler import SamplerConfig
from mcia.evaluation import motion_metrics as mm
from mcia.evaluation import realism
from mcia.evaluation import seams
from mcia.evaluation.held_out import held_out_windows, median_skeletons, partner_drift, window_metrics
from mcia.interaction.space import SpaceConfig

SPACING_M = 3.0  # samples side by side in the animation


@dataclass(frozen=True)
class GoalTargets:
    """What the model must reach on held-out data (no seam blending; measured at --ddim-steps)."""

    seam_jump_m: float = 0.05  # median pelvis seam jump of the inpainted samples (m)
    fighting_seam_jump_m: float = 0.08  # the same for a model of the fighting motion type
    seam_jerk_peak_x_data_jerk: float = 2.0  # raw seam jerk peak at most this times the data's mean jerk
    partner_distance_tolerance: float = 0.15  # median partner hip distance within this share of the data's
    penetration_share: float = 0.01  # at most this share of frames with partner hips closer than 0.2 m
    foot_skating_x_data: float = 1.0  # foot skating at most this times the data's


@dataclass(frozen=True)
class SampleQualityConfig:
    """Mirrored one to one on the command line."""

    model: Optional[str] = None  # a model.msgpack; None = the built-in model
    out: str = "out/sample_quality"  # output directory
    samples: int = 64  # windows of each kind
    sampler: SamplerConfig = SamplerConfig()
    seed: int = 0  # PRNG seed of the samples
    # Source data; "" = the directory the model was trained on (its meta)
    data: str = dataclasses.field(default="", metadata={"aliases": ("bvh-dir",)})
    cache: str = cache_field()  # dataset cache directory
    observed_frames: int = SpaceConfig.observed  # H: frames given to the inpainted samples
    motion_type: Optional[str] = None  # None = the model's first motion type
    animated: int = 4  # samples in each animation
    targets: GoalTargets = GoalTargets()

    def __post_init__(self):
        for name in ("samples", "observed_frames"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.animated < 0:
            raise ValueError(f"--animated must be >= 0, got {self.animated}")


# ----------------------------------------------------------------------------- metrics


SEAM_KEYS = ("seam_jump_m", "seam_jump_body_m", "seam_jerk_peak")


def seam_scalars(positions: np.ndarray, seam: int, half: int) -> dict:
    """Median pelvis and body seam jump (m) and raw seam jerk peak of windows ``[N, 2, F, 22, 3]``
    whose frames ``seam:`` follow a given prefix (:mod:`mcia.evaluation.seams`)."""
    summary = seams.summarize(seams.seam_scores(jnp.asarray(positions), seam, half))
    return {k: round(summary[k], 6) for k in SEAM_KEYS}


def fid_scalars(pair: np.ndarray, reference: dict) -> dict:
    """FID_k, FID_g, FID_i (Bailando's kinetic and geometric features, the interaction features) of
    pair windows ``[N, 2, F, 22, 3]`` against ``reference`` Gaussians (:func:`realism.reference_stats`)."""
    stats = realism.reference_stats(pair)
    return {f"fid_{name[0]}": round(realism.fid(stats[name], reference[name]), 4) for name in realism.FEATURE_SETS}


def goal(value: float, target, met: bool) -> dict:
    """One goal as the JSON reports it: the measured value, the target (a bound or an interval), met."""
    rounded = [round(float(t), 6) for t in target] if isinstance(target, (tuple, list)) else round(float(target), 6)
    return {"value": round(float(value), 6), "target": rounded, "met": bool(met)}


def goals(kinds: dict, data: dict, targets: GoalTargets, motion_name: str) -> dict:
    """The continuation goals: per kind (``unconditional``, ``inpainted``: scalar dicts) partner
    distance, penetration and foot skating against the data's (``data``: the data's scalars with
    its seam numbers); for the inpainted kind the seam jump and raw seam jerk peak."""
    d = data["median_partner_hip_distance_m"]
    band = (d * (1 - targets.partner_distance_tolerance), d * (1 + targets.partner_distance_tolerance))
    out = {}
    for name, k in kinds.items():
        hip = k["median_partner_hip_distance_m"]
        out[f"{name}_median_partner_hip_distance_m"] = goal(hip, band, band[0] <= hip <= band[1])
        out[f"{name}_penetration_share"] = goal(k["penetration_share"], targets.penetration_share,
                                                k["penetration_share"] <= targets.penetration_share)
        skating = targets.foot_skating_x_data * data["foot_skating"]
        out[f"{name}_foot_skating"] = goal(k["foot_skating"], skating, k["foot_skating"] <= skating)
    inpainted = kinds["inpainted"]
    jump = targets.fighting_seam_jump_m if motion_name == "fighting" else targets.seam_jump_m
    out["inpainted_seam_jump_m"] = goal(inpainted["seam_jump_m"], jump, inpainted["seam_jump_m"] <= jump)
    jerk = targets.seam_jerk_peak_x_data_jerk * data["mean_jerk"]
    out["inpainted_seam_jerk_peak"] = goal(inpainted["seam_jerk_peak"], jerk, inpainted["seam_jerk_peak"] <= jerk)
    out["all"] = all(g["met"] for g in out.values())
    return out


# ----------------------------------------------------------------------------- pictures


def side_by_side(positions: np.ndarray, count: int) -> np.ndarray:
    """First ``count`` windows ``[N, 2, F, 22, 3]`` -> characters ``[2 count, F, 22, 3]``, the
    windows ``SPACING_M`` apart along x (person A of window k is character 2k, B is 2k + 1)."""
    chosen = positions[:count]
    offsets = (np.arange(len(chosen)) - (len(chosen) - 1) / 2) * SPACING_M
    shifted = chosen + np.stack([offsets, np.zeros_like(offsets), np.zeros_like(offsets)], -1)[:, None, None, None]
    return shifted.reshape((-1,) + chosen.shape[2:])


def write_pictures(out: Path, kinds: dict, data_hip: np.ndarray, animated: int, observed: int) -> list[str]:
    files = [
        viz.plot_densities(
            {**{f"{name} samples": k["hip_distance"] for name, k in kinds.items()}, "held-out data": data_hip},
            out / "hip_distance.png",
            xlabel="partner hip distance (m)",
        )
    ]
    for name, k in kinds.items():
        if animated == 0:
            continue
        characters = side_by_side(k["positions"], animated)
        frames = characters.shape[1]
        title = f"{name} samples" + (f" (first {observed} frames given)" if name == "inpainted" else "")
        files.append(viz.animate(characters, out / f"samples_{name}.gif", title=title))
        keys = sorted({0, frames // 3, (2 * frames) // 3, frames - 1})
        files.append(viz.keyframe_figure(characters, out / f"keyframes_{name}.png", keys, title=title))
    return [str(f) for f in files]


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(SampleQualityConfig, argv, description=__doc__, aliases={"steps": "ddim-steps"})
    start_time = time.time()
    model_path = Path(config.model) if config.model else pretrained.DEFAULT_MODEL_PATH
    model = pretrained.load_model(model_path)
    meta = model.meta
    motion_name = config.motion_type or model.motion_types[0]
    motion_type = pretrained.motion_type_index(model, motion_name)
    test, data_info = held_out_windows(meta, config.data, config.cache)
    frames = test.shape[2]
    if config.observed_frames >= frames:
        raise ValueError(f"--observed-frames {config.observed_frames} leaves nothing to generate in {frames}-frame windows")
    if frames > model.config.max_frames:
        raise ValueError(f"held-out windows of {frames} frames exceed the model's max_frames {model.config.max_frames}")
    print(f"model {model_path} (step {meta.get('step')}, width {model.config.width}, "
          f"{model.config.blocks} blocks); {len(test)} held-out windows of {frames} frames, "
          f"pairs {data_info['test_pairs']}")

    sampler = pretrained.resolve_sampler(model, config.sampler)
    pretrained.warn_step_mismatch(model, sampler, model_path)
    n, h = config.samples, config.observed_frames
    key_uncond, key_inpaint = jax.random.split(jax.random.PRNGKey(config.seed))
    chosen = np.linspace(0, len(test) - 1, n).round().astype(int)  # spread over the held-out pairs
    observed = rep.normalize(jnp.asarray(test[chosen]), model.stats)  # [n, 2, F, 262]
    masks = {
        "unconditional": jnp.zeros((n, 2, frames, 1)),
        "inpainted": jnp.zeros((n, 2, frames, 1)).at[:, :, :h].set(1.0),
    }
    inputs = {"unconditional": (key_uncond, jnp.zeros_like(observed)), "inpainted": (key_inpaint, observed)}

    def to_positions(x: jax.Array) -> np.ndarray:
        return np.asarray(rep.features_to_positions(rep.denormalize(x, model.stats)))

    data_positions = np.asarray(rep.features_to_positions(jnp.asarray(test)))  # [M, 2, F, 22, 3]
    references = jnp.asarray(median_skeletons(data_positions))
    data = {k: np.asarray(v) for k, v in window_metrics(jnp.asarray(data_positions), references, 0).items()}
    # The data's drift over the frames the inpainted samples generate (the other data scores: every frame).
    data_drift = float(partner_drift(jnp.asarray(data["hip_distance"]), h))
    kinds, timing = {}, {}
    for name, mask in masks.items():
        key, obs = inputs[name]
        t0 = time.time()
        x0 = pretrained.sample_batch(model, jax.random.split(key, n), obs, mask, motion_type, sampler)
        x0 = jax.block_until_ready(x0)
        timing[name] = round(time.time() - t0, 2)
        positions = to_positions(x0)
        mm.check_finite(positions, f"{name} samples")
        scores = window_metrics(jnp.asarray(positions), references, h if name == "inpainted" else 0)
        kinds[name] = {k: np.asarray(v) for k, v in scores.items()} | {"positions": positions}
        print(f"{name}: {n} windows in {timing[name]:.1f} s (compile included)")

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    files = write_pictures(out, kinds, data["hip_distance"], min(config.animated, n), h)

    scalar_keys = ("median_partner_hip_distance_m", "penetration_share", "foot_skating", "bone_length_error_m",
                   "mean_jerk", "foot_contact_share", "partner_drift_m")
    scalars = lambda m: {k: round(float(m[k]), 6) for k in scalar_keys}  # noqa: E731
    # The seam: last observed -> first generated frame of the inpainted samples, the data at the same frame.
    half = seams.fitting_half(frames, h)
    data_s = scalars(data) | seam_scalars(data_positions, h, half) | {"partner_drift_m": round(data_drift, 6)}
    inpainted_s = scalars(kinds["inpainted"]) | seam_scalars(kinds["inpainted"]["positions"], h, half)
    # FID of the generated frames h: against every held-out window's frames h:; the data's own is
    # the split-half floor (one half of the held-out windows against the other).
    reference = realism.reference_stats(data_positions[:, :, h:])
    fids = {name: fid_scalars(kinds[name]["positions"][:, :, h:], reference) for name in kinds}
    data_s |= {f"fid_{k[0]}": round(v, 4) for k, v in realism.split_half_fid(data_positions[:, :, h:]).items()}
    inpainted_s |= fids["inpainted"]
    result = {**scalars(kinds["unconditional"]), **fids["unconditional"]}
    result |= {f"inpainted_{k}": v for k, v in inpainted_s.items() if k not in SEAM_KEYS}
    result |= {k: inpainted_s[k] for k in SEAM_KEYS}  # the seam exists only where a prefix was given
    result |= {f"data_{k}": v for k, v in data_s.items()}
    result["goals"] = goals({"unconditional": scalars(kinds["unconditional"]), "inpainted": inpainted_s}, data_s,
                            config.targets, motion_name)
    result |= {
        "foot_skating_unit": "m/frame (30 fps)",
        "samples": n,
        "observed_frames": h,
        "frames": frames,
        "seam_jerk_half_window": half,
        "ddim_steps": sampler.num_steps,
        "ddim_spacing": sampler.timestep_spacing,
        "solver": sampler.solver,
        "cfg_scale": sampler.cfg_scale,
        "prefix_cfg": [sampler.prefix_cfg_scale, sampler.prefix_cfg_steps],  # scale, guided steps
        "model_step": meta.get("step"),
        "sampling_seconds": timing,
        "seconds": round(time.time() - start_time, 1),
    }
    record = {
        **result,
        "config": recorded(config),
        "model": str(model_path),
        "data": data_info,
        "reference_bone_lengths_m": np.round(np.asarray(references), 4).tolist(),
        "hip_distance_quantiles_m": {
            name: np.round(np.quantile(v, [0.05, 0.25, 0.5, 0.75, 0.95]), 3).tolist()
            for name, v in [("unconditional", kinds["unconditional"]["hip_distance"]),
                            ("inpainted", kinds["inpainted"]["hip_distance"]), ("data", data["hip_distance"])]
        },
        "files": files,
    }
    (out / "quality.json").write_text(json.dumps(record, indent=2))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    run_main(main)
