"""Generate a multi-character dance scene with the coordinatable interaction space.

    python -m experiments.generate --characters N --clips T --seed S [--planner learned|random|keep|PATH] --out DIR

Writes ``scene.npz`` (world joint positions ``[N, frames, 22, 3]`` of the real characters and
the partner table of every clip), one BVH per character, an animation with each current pair in
its own colour, a key-frame figure of a transition, and prints, last, one JSON line with
``characters``, ``frames``, ``hip_distance_m``, ``non_partner_close_share``, ``transitions``
(pairs formed that did not dance together in the clip before) and ``seconds``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from mcia import viz
from mcia.cli import parse_config, run_main
from mcia.data.export import write_smpl_bvh
from mcia.data.skeleton import FPS
from mcia.diffusion import pretrained
from mcia.evaluation import scene_metrics as sm
from mcia.interaction import scene as SC
from mcia.interaction.space import SpaceConfig
from mcia.planner import policy_by_name


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    characters: int = 8  # characters in the scene
    clips: int = 6  # clips of one second, the first included
    seed: int = 0  # PRNG seed (same seed, same scene)
    planner: str = "learned"  # learned (the built-in planner), random, keep (partners never change), or a path
    matchings_only: bool = False  # random planner: only the three perfect matchings
    model: str = str(pretrained.DEFAULT_MODEL_PATH)  # the two-character model
    out: str = "out/generate"  # output directory
    spacing: float = SC.PAIR_SPACING  # metres between neighbouring pairs at the start
    facing: Literal["random", "centre", "same"] = "random"  # how the pairs face at the start
    space: SpaceConfig = SpaceConfig()
    video: Literal["gif", "mp4"] = "gif"  # animation format
    bvh: bool = True  # one BVH file per character

    def __post_init__(self):
        if self.characters < 2:
            raise ValueError(f"--characters must be at least 2, got {self.characters}")
        if self.clips < 1:
            raise ValueError(f"--clips must be at least 1, got {self.clips}")


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(GenerateConfig, argv, description=__doc__)
    policy = policy_by_name(config.planner, config.matchings_only)
    net = pretrained.load_model(config.model).net()
    space = config.space
    t0 = time.time()
    key = jax.random.PRNGKey(config.seed)
    k_start, k_roll = jax.random.split(key)
    start = jax.jit(SC.start_scene, static_argnums=(2, 3), static_argnames=("spacing", "facing"))
    scene, first = start(net, k_start, config.characters, space, spacing=config.spacing, facing=config.facing)
    clips = [first]
    if config.clips > 1:
        roll = jax.jit(lambda n, k, s: SC.rollout(n, k, s, config.clips - 1, policy, space))
        scene, rest = roll(net, k_roll, scene)
        clips.append(rest)
    positions = np.concatenate([np.asarray(c.positions) for c in clips])  # [T, C, w, 22, 3]
    partner = np.concatenate([np.asarray(c.partner) for c in clips])  # [T, C]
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
        "seconds": round(seconds, 2),
    }
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "scene.npz", positions=world.astype(np.float32), partner=partner.astype(np.int32),
             fps=FPS, frames_per_clip=frames_per_clip)
    if config.bvh:
        for i in range(n):
            write_smpl_bvh(out / f"character_{i:03d}.bvh", world[i], fps=FPS)
    groups = viz.partner_groups(partner, frames_per_clip)
    viz.animate(world, out / f"scene.{config.video}", fps=FPS, groups=groups, stride=2 if n > 16 else 1)
    changed = np.nonzero((partner[1:] != partner[:-1]).any(axis=1))[0]
    seam = (int(changed[0]) + 1) * frames_per_clip if len(changed) else frames_per_clip // 2
    key_frames = [max(0, seam - 20), max(0, seam - 10), seam, min(world.shape[1] - 1, seam + 10),
                  min(world.shape[1] - 1, seam + 25)]
    viz.keyframe_figure(world, out / "transition_keyframes.png", key_frames, groups=groups)
    (out / "metrics.json").write_text(json.dumps({**metrics, "config": dataclasses.asdict(config)}, indent=2))
    print(json.dumps(metrics))
    return metrics


if __name__ == "__main__":
    run_main(main)
