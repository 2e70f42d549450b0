"""Generate a multi-character dance scene with the coordinatable interaction space.

    python -m experiments.generate --characters N --clips T --seed S [--planner learned|random|keep|hold_then_repair[:K]|PATH] --out DIR

Writes ``scene.npz`` (world joint positions ``[N, frames, 22, 3]`` of the real characters and
the partner table of every clip), ``scene.glb`` (the whole scene for Blender: an armature per
character with the model's rotations, 30 fps), ``scene.html`` (a self-contained viewer; open it
in a browser), ``partners.json`` (per clip: frames and who dances with whom), one BVH per
character, an animation (``--video gif|mp4|none``) with each current pair in its own colour, a
key-frame figure of a transition, and prints, last, one JSON line with
``characters``, ``frames``, ``hip_distance_m``, ``non_partner_close_share``, ``transitions``
(pairs formed that did not dance together in the clip before), ``distinct_partners_mean`` (over
the characters, how many different partners each had over the whole scene), ``partnered_share``
(the share of (clip, character) samples danced with a real partner, not a virtual one), ``seconds`` (all
of it, compilation included), ``seconds_per_clip`` and ``realtime_factor`` (the clips after the
first, compiled ahead: seconds of motion per second of wall time), ``rollout_compile_seconds`` and
``peak_memory_mb`` (the process's peak resident memory).
"""

from __future__ import annotations

import dataclasses
import json
import resource
import sys
import time
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from mcia import representation as rep
from mcia import viewer, viz
from mcia.cli import parse_config, run_main, recorded
from mcia.data import gltf
from mcia.data.export import write_partners_json, write_smpl_bvh
from mcia.data.skeleton import FPS
from mcia.diffusion import pretrained
from mcia.evaluation import scene_metrics as sm
from mcia.interaction import scene as SC
from mcia.interaction.space import SpaceConfig, for_model
from mcia.planner import policy_by_name


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    characters: int = 8  # characters in the scene
    clips: int = 6  # clips of one second, the first included
    seed: int = 0  # PRNG seed (same seed, same scene)
    planner: str = "learned"  # learned (the built-in planner), random, keep (partners never change), hold_then_repair[:K] (keep K clips, default the reward's div_tenure (3), then the least-met matching), or a path
    matchings_only: bool = False  # random planner: only the three perfect matchings
    model: str = str(pretrained.DEFAULT_MODEL_PATH)  # the two-character model
    out: str = "out/generate"  # output directory
    spacing: float = SC.PAIR_SPACING  # metres between neighbouring pairs at the start
    facing: Literal["random", "centre", "same"] = "random"  # how the pairs face at the start
    reform_every: int = SC.REFORM_EVERY  # re-form the planning units by distance every this many clips (0: never)
    # when re-forming, dancers who met in their last clips count as this many metres farther apart
    # (0: distance alone, the paper's greedy strategy; > 0 mixes the crowd: see scene.form_units)
    met_penalty_m: float = SC.MET_PENALTY_M
    # a unit whose dancers stand farther apart than this (m) keeps its grouping (0: no limit)
    reach_m: float = SC.REACH_M
    space: SpaceConfig = SpaceConfig()
    video: Literal["gif", "mp4", "none"] = "gif"  # animation format (none: no animation)
    bvh: bool = True  # one BVH file per character

    def __post_init__(self):
        if self.characters < 2:
            raise ValueError(f"--characters must be at least 2, got {self.characters}")
        if self.clips < 1:
            raise ValueError(f"--clips must be at least 1, got {self.clips}")
        if self.reform_every < 0:
            raise ValueError(f"--reform-every must be at least 0 (0: never), got {self.reform_every}")
        SC.check_metres(self.met_penalty_m, "--met-penalty-m")
        SC.check_metres(self.reach_m, "--reach-m", " (0: no limit)")


def check_outputs(config: GenerateConfig) -> None:
    """What the output step needs, checked before any work: a directory for ``--out``, ffmpeg for mp4."""
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {config.out}: exists and is not a directory")
    if config.video == "mp4":
        from matplotlib import animation

        if not animation.writers.is_available("ffmpeg"):
            raise ValueError("--video mp4 needs ffmpeg on PATH; use --video gif or --video none")


def model_rotations(model) -> bool:
    """Whether the model was trained on real rotations (SBU has none: its rotation outputs mean nothing)."""
    return model.meta.get("data", {}).get("valid_features", rep.FEATURE_DIM) >= rep.FEATURE_DIM


def distinct_partners(partner: np.ndarray) -> np.ndarray:
    """How many different partners each character had. partner ``[T, N]`` (-1 single) -> ``[N]``."""
    partner = np.asarray(partner)
    return np.array([len(np.unique(col[col >= 0])) for col in partner.T], np.int64)


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(GenerateConfig, argv, description=__doc__)
    check_outputs(config)
    policy = policy_by_name(config.planner, config.matchings_only, reach_m=config.reach_m)
    model = pretrained.load_model(config.model)
    config = dataclasses.replace(config, space=for_model(model, config.space, config.model))
    net = model.net()
    space = config.space
    t0 = time.time()
    key = jax.random.PRNGKey(config.seed)
    k_start, k_roll = jax.random.split(key)
    start = jax.jit(SC.start_scene, static_argnums=(2, 3), static_argnames=("spacing", "facing"))
    bar = tqdm(total=config.clips, unit="clip", desc="generate", file=sys.stderr)
    scene, first = start(net, k_start, config.characters, space, spacing=config.spacing, facing=config.facing)
    jax.block_until_ready(first)
    bar.update(1)
    clips = [first]
    if config.clips > 1:
        roll = jax.jit(lambda n, k, s: SC.rollout(n, k, s, config.clips - 1, policy, space,
                                                  progress=lambda i: bar.update(1),
                                                  reform_every=config.reform_every,
                                                  met_penalty_m=config.met_penalty_m,
                                                  reach_m=config.reach_m))
        t_compile = time.time()
        roll = roll.lower(net, k_roll, scene).compile()
        compile_seconds = time.time() - t_compile
        t_roll = time.time()
        scene, rest = roll(net, k_roll, scene)
        jax.block_until_ready(rest)
        per_clip = (time.time() - t_roll) / (config.clips - 1)
        clips.append(rest)
    bar.close()
    positions = np.concatenate([np.asarray(c.positions) for c in clips])  # [T, C, w, 22, 3]
    partner = np.concatenate([np.asarray(c.partner) for c in clips])  # [T, C]
    rotations = np.concatenate([np.asarray(c.rotations) for c in clips])  # [T, C, w, 21, 6]
    seconds = time.time() - t0
    real = np.asarray(scene.real) > 0
    n = config.characters
    world = np.moveaxis(positions, 1, 0).reshape(positions.shape[1], -1, 22, 3)[real]  # [N, frames, 22, 3]
    partner = partner[:, real]
    # Partner slots -> indices among the real characters (real slots are the first N here).
    frames_per_clip = positions.shape[2]
    frame_partner = np.repeat(partner, frames_per_clip, axis=0)
    metrics = {
        "characters": n,
        "frames": int(world.shape[1]),
        "hip_distance_m": float(sm.hip_distance(jnp.asarray(world), jnp.ones(n))),
        "non_partner_close_share": float(sm.non_partner_close_share(jnp.asarray(world), jnp.asarray(frame_partner),
                                                                     jnp.ones(n))),
        "transitions": int(sm.new_pairs(jnp.asarray(partner), jnp.ones(n))),
        "distinct_partners_mean": round(float(distinct_partners(partner).mean()), 3),
        "partnered_share": round(float((partner >= 0).mean()), 4),  # (clip, character) with a real partner
        "seconds": round(seconds, 2),
    }
    if config.clips > 1:  # the clips after the first, compiled ahead: what a clip costs once running
        metrics.update(seconds_per_clip=round(per_clip, 3), rollout_compile_seconds=round(compile_seconds, 2),
                       realtime_factor=round(space.new / FPS / per_clip, 3))
    metrics["peak_memory_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "scene.npz", positions=world.astype(np.float32), partner=partner.astype(np.int32),
             fps=FPS, frames_per_clip=frames_per_clip)
    joint_rotations = None
    if model_rotations(model):
        six = np.moveaxis(rotations, 1, 0).reshape(rotations.shape[1], -1, 21, 6)[real]  # [N, frames, 21, 6]
        joint_rotations = gltf.rotations_from_6d(six)
    gltf.write_scene_glb(out / "scene.glb", world, joint_rotations, partners=partner, frames_per_clip=frames_per_clip,
                         fps=FPS)
    viewer.write_scene_html(out / "scene.html", world, partner, frames_per_clip, fps=FPS,
                            title=f"mcia scene: {n} characters, seed {config.seed}")
    write_partners_json(out / "partners.json", partner, frames_per_clip, fps=FPS)
    if config.bvh:
        for i in range(n):
            write_smpl_bvh(out / f"character_{i:03d}.bvh", world[i], fps=FPS)
    groups = viz.partner_groups(partner, frames_per_clip)
    if config.video != "none":
        viz.animate(world, out / f"scene.{config.video}", fps=FPS, groups=groups, stride=2 if n > 16 else 1)
    changed = np.nonzero((partner[1:] != partner[:-1]).any(axis=1))[0]
    seam = (int(changed[0]) + 1) * frames_per_clip if len(changed) else frames_per_clip // 2
    key_frames = [max(0, seam - 20), max(0, seam - 10), seam, min(world.shape[1] - 1, seam + 10),
                  min(world.shape[1] - 1, seam + 25)]
    viz.keyframe_figure(world, out / "transition_keyframes.png", key_frames, groups=groups)
    (out / "metrics.json").write_text(json.dumps({**metrics, "config": recorded(config)}, indent=2))
    print(json.dumps(metrics))
    return metrics


if __name__ == "__main__":
    run_main(main)
