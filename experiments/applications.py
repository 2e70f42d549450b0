"""Table 2 of the paper: extended applications of the coordinatable interaction space.

    python -m experiments.applications [--seeds 8] [--fighting-model PATH] --out DIR

Rows (all driven by the learned planner — the shipped one or ``--planner`` — unchanged):

- ``adding_characters``: a scene starts with 4 characters (capacity 12); a new pair joins after
  every clip until there are 12. Newcomers stand on free spots of the start grid, their first
  clip generated unobserved; the planning units are re-formed on the host between clips, so the
  seeds of this row run one after another (each clip is one compiled call);
- ``large_scene_32``, ``large_scene_64``: 32 and 64 characters generated at once, all seeds in
  one jit-compiled, vmapped call;
- ``transfer_fighting``: the dance-trained planner, unchanged, driving scenes of the second
  two-character model (SBU Kinect kicking, pushing, punching; research use only, cite Yun et al.
  2012), 16 characters — when that model is available (``--fighting-model``, default the shipped
  one); otherwise the table says it is not, and why.

Writes ``table2.md``, ``table2.json`` (``{"rows": [...]}``, the row form of Table 1),
``adding_characters_keyframes.png`` (paper Fig. 9 style), ``large_scene_64_keyframes.png`` (Fig.
10 style), ``transfer_fighting_keyframes.png`` (Fig. 8 style), and prints, last, one JSON line
with the seconds per seed of each row.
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
from mcia.cli import parse_config, portable, recorded, run_main
from mcia.data.dataset import cache_field
from mcia.diffusion import pretrained
from mcia.evaluation import episodes as EV
from mcia.evaluation import reference as REF
from mcia.evaluation.methods import fmt, policy_for, run_method, space_for
from mcia.interaction import env as E
from mcia.interaction import scene as SC
from mcia.interaction.space import SpaceConfig, for_model

DEFAULT_FIGHTING_MODEL = Path(pretrained.DEFAULT_MODEL_PATH).parents[1] / "fighting" / "model.msgpack"
ROWS = ("adding_characters", "large_scene_32", "large_scene_64", "transfer_fighting")
Row = Literal["adding_characters", "large_scene_32", "large_scene_64", "transfer_fighting"]


@dataclasses.dataclass(frozen=True)
class ApplicationsConfig:
    out: str = "out/applications"  # output directory
    seeds: int = 8  # episodes per row
    clips: int = 6  # clips per episode, the first included
    planner: str = "learned"  # the shipped planner, or a planner checkpoint
    model: str = str(pretrained.DEFAULT_MODEL_PATH)  # the two-character (dance) model
    fighting_model: str = str(DEFAULT_FIGHTING_MODEL)  # the second model, for the transfer row
    rows: tuple[Row, ...] = ROWS  # rows to run
    start_characters: int = 4  # adding_characters: characters at the start
    max_characters: int = 12  # adding_characters: characters at the end (the capacity)
    transfer_characters: int = 16  # transfer_fighting: characters
    # Source data for the data's mean jerk; "" = the model's training data
    data: str = ""
    cache: str = cache_field()  # dataset cache directory
    space: SpaceConfig = E.PLANNING_SPACE  # the space the planner was trained in
    spacing: float = SC.PAIR_SPACING  # metres between neighbouring pairs at the start
    seed: int = 0  # PRNG seed of the episodes (same seed, same result)

    def __post_init__(self):
        unknown = sorted(set(self.rows) - set(ROWS))
        if unknown:
            raise ValueError(f"--rows: unknown {unknown}; known: {list(ROWS)}")
        if self.start_characters % 2 or self.max_characters % 4 or self.max_characters <= self.start_characters:
            raise ValueError("--start-characters must be even and below --max-characters, a multiple of 4")


# ----------------------------------------------------------------------------- adding characters


def adding_episode(net, key, config, space, bank, start_fn, clip_fn):
    """One episode in which a pair joins after every clip. -> (positions [T, C, w, 22, 3],
    partner [T, C], real per clip [T, C], raw (un-blended) positions [T, C, w, 22, 3])."""
    capacity = config.max_characters
    k_start, key = jax.random.split(key)
    scene, first = start_fn(net, k_start, config.start_characters, space, capacity, config.spacing)
    yaw_grid, origin_grid = SC.placement_frames(capacity, capacity, config.spacing, key=jax.random.fold_in(key, 7))
    # The start scene centres the grid on its first pairs; newcomers take the next grid spots.
    shift = origin_grid[: config.start_characters // 2].mean(axis=0)
    positions, partners, reals, raws = [first.positions[0]], [first.partner[0]], [scene.real], [first.raw_positions[0]]
    for k in range(1, config.clips):
        real_now = int(np.asarray(scene.real).sum())
        if real_now < capacity:
            pair = real_now // 2
            kb, key = jax.random.split(key)
            template = bank[jax.random.randint(kb, (1,), 0, bank.shape[0])]
            scene = SC.add_characters(scene, 2, template, np.asarray(yaw_grid)[pair:pair + 1],
                                      np.asarray(origin_grid - shift)[pair:pair + 1])
        k_clip, key = jax.random.split(key)
        scene, clip = clip_fn(net, k_clip, scene)
        positions.append(clip.positions[0])
        partners.append(clip.partner[0])
        reals.append(scene.real)
        raws.append(clip.raw_positions[0])
    return jnp.stack(positions), jnp.stack(partners), jnp.stack(reals), jnp.stack(raws)


def run_adding(net, config, policy, space, keys, radii):
    """The adding_characters row: seeds one after another (units are re-formed on the host);
    each clip is a one-clip ``rollout``, compiled once (the capacity fixes every shape)."""
    bank = E.generate_bank(net, jax.random.PRNGKey(config.seed + 77), 16, space)
    start_fn = jax.jit(SC.start_scene, static_argnums=(2, 3, 4, 5))
    clip_fn = jax.jit(lambda n, k, s: SC.rollout(n, k, s, 1, policy, space))
    metrics_fn = jax.jit(lambda p, q, r, raw: EV.episode_metrics(p, q, r, EV.TS_HALF, raw, radii))
    all_metrics, first_episode = [], None
    t0 = time.time()
    for i, k in enumerate(keys):
        pos, partner, real, raw = adding_episode(net, k, config, space, bank, start_fn, clip_fn)
        all_metrics.append(metrics_fn(pos, partner, real, raw))
        if i == 0:
            first_episode = (pos, partner, real)
        print(f"  adding_characters seed {i + 1}/{len(keys)}: {time.time() - t0:.0f} s", flush=True)
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *all_metrics)
    return stacked, first_episode, time.time() - t0


def adding_figure(episode, out: Path) -> Path:
    pos, partner, real = (np.asarray(x) for x in episode[:3])
    t, c, w = pos.shape[:3]
    final = real[-1] > 0
    world = np.moveaxis(pos, 1, 0).reshape(c, t * w, 22, 3)[final]
    joined = np.nonzero(final & (real[1] > 0) & ~(real[0] > 0))[0]
    seam = w  # the first newcomers appear in clip 1
    frames = [seam, seam + 8, seam + 16, seam + 24, seam + 36, seam + 48]
    frames = [f for f in frames if f < world.shape[1]]
    highlight = np.isin(np.nonzero(final)[0], joined)
    return viz.keyframe_figure(world, out, frames, highlight=highlight,
                               title="adding characters: a new pair (coloured) joins the scene")


# ----------------------------------------------------------------------------- table


def table_markdown(rows: list[dict], notes: list[str]) -> str:
    lines = ["# Table 2: extended applications", "",
             "| application | N | TS ↓ | TS_raw ↓ | seam jump (m) | HD (m) ↑ | non-partner < 0.3 m | non-partner contact > 2 cm "
             "| foot skating (m/frame) | PFC ↓ | FID_k ↓ | FID_g ↓ | FID_i ↓ | seeds |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.get("unavailable"):
            lines.append(f"| {r['method']} | {r['characters']} | not available: {r['unavailable']} |" + " |" * 11)
            continue
        lines.append(f"| {r['method']} | {r['characters']} | {fmt(r['TS'], r['TS_std'])} | {fmt(r['TS_raw'])} | "
                     f"{fmt(r['seam_jump_m'])} | {fmt(r['HD'], r['HD_std'])} | {100 * r['non_partner_close_share']:.2f} % | "
                     f"{100 * r['contact_depth_share']:.2f} % | {fmt(r['foot_skating'], digits=4)} | "
                     f"{fmt(r['PFC'], digits=2)} | {fmt(r['FID_k'], digits=2)} | {fmt(r['FID_g'], digits=2)} | "
                     f"{fmt(r['FID_i'], digits=2)} | {r['seeds']} |")
    return "\n".join(lines + [""] + notes) + "\n"


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(ApplicationsConfig, argv, description=__doc__)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    model = pretrained.load_model(config.model)
    requested_space = config.space  # the fighting model resolves its own solver from it
    config = dataclasses.replace(config, space=for_model(model, config.space, config.model))
    net = model.net()
    ref, ref_where = REF.reference_for(config.model, model, config.space.new, config.data, config.cache)
    data_jerk, fid_ref = float(ref["data_mean_jerk"]), REF.feature_stats(ref)
    policy = policy_for("Ours", config.planner)
    space = space_for("Ours", config.space)
    keys = jax.random.split(jax.random.PRNGKey(config.seed), config.seeds)
    rows, timing, notes = [], {}, []

    def batched_row(name, net_, n, reference, figure, space_=config.space):
        metrics, episodes, compile_s, run_s = run_method(net_, "Ours", n, config.clips, space_, config.spacing,
                                                         policy, keys, None, keep_episodes=True,
                                                         radii=reference["bone_radii"])
        row = {"method": name, "characters": n, "compile_s": round(compile_s, 1),
               **EV.summarize(metrics, float(reference["data_mean_jerk"]), REF.feature_stats(reference))}
        viz.transition_keyframes(episodes, name.replace("_", " "), out / figure)
        timing[name] = round(run_s / config.seeds, 3)
        return row

    for name in config.rows:
        t0 = time.time()
        if name == "adding_characters":
            metrics, episode, run_s = run_adding(net, config, policy, space, keys, ref["bone_radii"])
            rows.append({"method": name, "characters": config.max_characters,
                         "start_characters": config.start_characters, **EV.summarize(metrics, data_jerk, fid_ref)})
            adding_figure(episode, out / "adding_characters_keyframes.png")
            timing[name] = round(run_s / config.seeds, 3)
        elif name.startswith("large_scene_"):
            n = int(name.rsplit("_", 1)[1])
            rows.append(batched_row(name, net, n, ref, f"{name}_keyframes.png"))
        elif name == "transfer_fighting":
            path = Path(config.fighting_model)
            if not path.is_file():
                rows.append({"method": name, "characters": config.transfer_characters,
                             "unavailable": f"no fighting model at {path} (train one: see mcia/assets/fighting/TRAINING.md)"})
                continue
            fighting = pretrained.load_model(path)
            f_ref, f_where = REF.reference_for(path, fighting, config.space.new, "", config.cache)
            f_jerk = float(f_ref["data_mean_jerk"])
            f_space = for_model(fighting, requested_space, str(path))
            row = batched_row(name, fighting.net(), config.transfer_characters, f_ref, f"{name}_keyframes.png",
                              f_space)
            row["solver"] = f_space.sampler.solver
            row["model"] = portable(str(path))  # relative to the repository root when inside it
            row["motion_type"] = fighting.motion_types[0]
            rows.append(row)
            notes.append(f"transfer_fighting: the salsa-trained planner unchanged on `{path.name}` "
                         f"({fighting.motion_types[0]}; {f_space.steps_label}, the model's own solver); AUJ, FIDs and contact radii against the SBU reference "
                         f"({f_where}; mean jerk {f_jerk:.4f}). "
                         "SBU Kinect data: research use only, cite Yun et al., CVPR Workshops (HAU3D) 2012.")
        r = rows[-1]
        if not r.get("unavailable"):
            print(f"{name:18s} N={r['characters']:3d}: TS {r['TS']:.4f} AUJ {r['AUJ']:.3f} HD {r['HD']:.3f} ± "
                  f"{r['HD_std']:.3f} close {100 * r['non_partner_close_share']:.3f} % ({time.time() - t0:.0f} s)",
                  flush=True)
    notes = [f"Seeds {config.seeds}, {config.clips} clips an episode, {config.space.steps_label}, the learned "
             f"planner (`{config.planner}`); dance rows against the salsa data's mean jerk {data_jerk:.4f}. "
             f"adding_characters: {config.start_characters} characters at the start, a pair joins after every clip up "
             f"to {config.max_characters} (metrics over the frames each character is in the scene). Columns as in "
             f"Table 1; dance reference statistics: {ref_where}."] + notes
    (out / "table2.md").write_text(table_markdown(rows, notes))
    (out / "table2.json").write_text(json.dumps({"rows": rows, "config": recorded(config)}, indent=2))
    print((out / "table2.md").read_text())
    summary = {"seconds_per_seed": timing, "seeds": config.seeds, "out": str(out)}
    print(json.dumps(summary))
    return {"rows": rows, **summary}


if __name__ == "__main__":
    run_main(main)
