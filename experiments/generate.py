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

import jax
import jax.numpy as jnp
import numpy as np

from mcia import viz
from mcia.cli import parse_config, run_main
from mcia.data.export import write_smpl_bvh
from mcia.data.skeleton import FPS
from mcia.diffusion import pretrained
from mcia.diffusion.sampler import SamplerConfig
from mcia.evaluation import scene_metrics as sm
from mcia.interaction import scene as SC
from mcia.interaction.space import SpaceConfig, net_from_model


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    characters: int = 8
    clips: int = 6
    seed: int = 0
    planner: str = "learned"  # learned (the built-in planner), random, keep (partners never change), or a path
    matchings_only: bool = False  # random planner: only the three perfect matchings
    model: str = str(pretrained.DEFAULT_MODEL_PATH)
    out: str = "out/generate"
    spacing: float = 2.5  # metres between neighbouring pairs at the start
    facing: str = "random"  # random, centre or same
    order: str = "sequential"  # sequential (the paper's) or parallel
    guidance: bool = True
    guidance_scale: float = 10.0
    acc_weight: float = 0.0
    tau: float = 1.0
    ddim_steps: int = 20
    video: str = "gif"
    bvh: bool = True


def space_config(config: GenerateConfig) -> SpaceConfig:
    return SpaceConfig(tau=config.tau, guidance_scale=config.guidance_scale, guidance=config.guidance,
                       acc_weight=config.acc_weight,
                       order=config.order, sampler=SamplerConfig(num_steps=config.ddim_steps))


def make_policy(config: GenerateConfig):
    if config.planner == "random":
        return lambda k, s: SC.random_policy(k, s, config.matchings_only)
    if config.planner == "keep":
        return SC.keep_policy
    from mcia.planner import DEFAULT_PLANNER_PATH

    path = DEFAULT_PLANNER_PATH if config.planner == "learned" else Path(config.planner)
    if not path.is_file():
        raise ValueError(f"--planner {config.planner!r}: not 'learned', 'random', 'keep' or a planner checkpoint file")
    from mcia import checkpoint

    _, meta = checkpoint.load(path)
    if meta.get("kind") != "planner":
        raise ValueError(f"{path}: not a planner checkpoint (kind {meta.get('kind')!r})")
    from mcia.planner import load_policy  # trained planners come from experiments.ppo

    return load_policy(path)


def partner_groups(partner: np.ndarray, frames_per_clip: int) -> np.ndarray:
    """Per-frame pair ids ``[F, N]`` for the animation (-1 single) from per-clip partners ``[T, N]``."""
    idx = np.arange(partner.shape[1])
    ids = np.where(partner >= 0, np.minimum(idx[None], partner), -1)
    return np.repeat(ids, frames_per_clip, axis=0)


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(GenerateConfig, argv, description=__doc__)
    if config.characters < 2:
        raise ValueError(f"--characters must be at least 2, got {config.characters}")
    if config.clips < 1:
        raise ValueError(f"--clips must be at least 1, got {config.clips}")
    policy = make_policy(config)
    model = pretrained.load_model(config.model)
    apply, net = net_from_model(model)
    space = space_config(config)
    t0 = time.time()
    key = jax.random.PRNGKey(config.seed)
    k_start, k_roll = jax.random.split(key)
    scene, first = SC.start_scene(apply, net, k_start, config.characters, space, spacing=config.spacing,
                                  facing=config.facing)
    clips = [first]
    if config.clips > 1:
        roll = jax.jit(lambda n, k, s: SC.rollout(apply, n, k, s, config.clips - 1, policy, space))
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
    groups = partner_groups(partner, frames_per_clip)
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
