"""Table 1 of the paper on our data: independent pairs, random planning, the learned planner.

    python -m experiments.evaluate [--seeds 32] [--characters 4 16] [--clips 6] [--planner PATH] --out DIR

Each method runs ``seeds`` episodes per scene size; the episodes of one (method, size) are ONE
jit-compiled call, ``vmap`` over seed keys (the same keys for every method). Methods (SPEC §6):

- ``independent_pairs``: InterGen as is — each pair continues with its partner, no cross-group
  guidance, no re-grouping — started on the same grid as the other methods;
- ``independent_pairs_origin``: the same, but every pair generated in its own canonical frame at
  the origin, as a two-character model places it when it knows nothing of the others;
- ``random_planning``: the coordinatable space (guidance on) with uniformly random re-groupings;
- ``learned_planner``: the coordinatable space driven by the planner (the shipped one, or ``--planner``).

Writes ``table1.md`` (mean ± std over seeds; the paper's claims checked), ``table1.json``
(``{"rows": [...]}``), ``hd_density.png`` (paper Fig. 6), ``ts_curves.png`` (the mean jerk
curve around the seams), ``transition_keyframes.png`` (paper Fig. 7 style) and prints, last,
one JSON line with the seconds per seed of each method and size.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Optional

import jax
import numpy as np

from mcia import sharding, viz
from mcia.cli import parse_config, run_main
from mcia.data import cmu
from mcia.data.dataset import DatasetConfig, prepare
from mcia.diffusion import pretrained
from mcia.diffusion.sampler import SamplerConfig
from mcia.evaluation import episodes as EV
from mcia.interaction import scene as SC
from mcia.interaction.space import SpaceConfig, net_from_model

METHODS = ("independent_pairs", "independent_pairs_origin", "random_planning", "learned_planner")
LABELS = {"independent_pairs": "independent pairs", "independent_pairs_origin": "independent pairs (at the origin)",
          "random_planning": "random planning", "learned_planner": "learned planner"}


@dataclasses.dataclass(frozen=True)
class EvaluateConfig:
    out: str = "out/evaluate"
    seeds: int = 32
    characters: tuple[int, ...] = (4, 16)
    clips: int = 6  # clips per episode, the first included (clips - 1 transitions per character)
    methods: tuple[str, ...] = METHODS
    planner: str = "learned"  # the shipped planner, or a planner checkpoint
    model: str = str(pretrained.DEFAULT_MODEL_PATH)
    data_dir: Optional[str] = None  # dataset for the data's mean jerk; None = the model's training data
    cache_dir: str = "data"
    ddim_steps: int = 8  # as the planner was trained
    guidance_scale: float = 10.0
    acc_weight: float = 0.0
    tau: float = 1.0
    spacing: float = 2.5
    seed: int = 0
    devices: int = 1  # devices the seeds are split over (0 = all available)

    def __post_init__(self):
        unknown = sorted(set(self.methods) - set(METHODS))
        if unknown:
            raise ValueError(f"--methods: unknown {unknown}; known: {list(METHODS)}")
        if self.seeds < 1 or self.clips < 2 or not self.characters or min(self.characters) < 2:
            raise ValueError(f"--seeds >= 1, --clips >= 2 and --characters >= 2 needed, got "
                             f"{self.seeds}, {self.clips}, {self.characters}")


def space_for(method: str, config) -> SpaceConfig:
    return SpaceConfig(tau=config.tau, guidance_scale=config.guidance_scale, acc_weight=config.acc_weight,
                       guidance=not method.startswith("independent_pairs"),
                       sampler=SamplerConfig(num_steps=config.ddim_steps))


def spacing_for(method: str, config) -> float:
    return 0.0 if method == "independent_pairs_origin" else config.spacing


def policy_for(method: str, planner: str):
    if method.startswith("independent_pairs"):
        return SC.keep_policy
    if method == "random_planning":
        return SC.random_policy
    from mcia.planner import DEFAULT_PLANNER_PATH, load_policy

    path = DEFAULT_PLANNER_PATH if planner == "learned" else Path(planner)
    if not path.is_file():
        raise ValueError(f"--planner {planner!r}: not 'learned' or a planner checkpoint file")
    return load_policy(path)


def data_jerk_for(model, data_dir: str | None, cache_dir: str) -> tuple[float, str]:
    """The data's mean jerk from the model's own held-out windows (its training data by default)."""
    train_config = model.meta.get("train_config", {})
    bvh_dir = data_dir or train_config.get("bvh_dir") or str(cmu.DEFAULT_DUET_DIR)
    dataset, _, _ = prepare(DatasetConfig(
        bvh_dir=bvh_dir, out=cache_dir, window=int(train_config.get("window", 40)),
        stride=int(train_config.get("stride", 5)), classes=tuple(train_config.get("classes", DatasetConfig.classes)),
        test_trials=tuple(model.meta.get("data", {}).get("test_pairs", ()))))
    windows, valid = (dataset.test, dataset.test_valid) if len(dataset.test) else (dataset.train, dataset.train_valid)
    return EV.data_mean_jerk(windows, valid), bvh_dir


def run_method(apply, net, method: str, characters: int, config, policy, keys, mesh, keep_episodes=False):
    """Compile and run one (method, size) batch. -> (metrics [K], episodes or None, compile s, run s)."""
    evaluate = EV.make_evaluator(apply, characters, config.clips, policy, space_for(method, config),
                                 spacing=spacing_for(method, config), keep_episodes=keep_episodes, mesh=mesh)
    t0 = time.time()
    compiled = evaluate.lower(net, keys).compile()
    compile_s = time.time() - t0
    t0 = time.time()
    out = jax.block_until_ready(compiled(net, keys))
    run_s = time.time() - t0
    metrics, episodes = out if keep_episodes else (out, None)
    return metrics, episodes, compile_s, run_s


def fmt(mean, std=None, digits=3):
    if mean is None:
        return "—"
    return f"{mean:.{digits}f}" + (f" ± {std:.{digits}f}" if std is not None else "")


def table_markdown(rows: list[dict], title: str, notes: list[str]) -> str:
    lines = [f"# {title}", "",
             "| method | N | TS ↓ | AUJ ↓ | HD (m) ↑ | non-partner < 0.3 m | foot skating (m/frame) | TS at re-groupings | seeds |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['characters']} | {fmt(r['TS'], r['TS_std'])} | {fmt(r['AUJ'])} | "
            f"{fmt(r['HD'], r['HD_std'])} | {100 * r['non_partner_close_share']:.3f} % | {fmt(r['foot_skating'], digits=4)} | "
            f"{fmt(r['TS_regroup'])} ({r['regroup_transitions']}) | {r['seeds']} |")
    lines += [""] + notes
    return "\n".join(lines) + "\n"


def claims(rows: list[dict], modes: dict) -> list[str]:
    """The paper's claims, checked on these rows (one line each)."""
    out = []
    by = {(r["method"], r["characters"]): r for r in rows}
    for n in sorted({r["characters"] for r in rows}):
        ind, rnd, lrn = (by.get((m, n)) for m in ("independent_pairs", "random_planning", "learned_planner"))
        origin = by.get(("independent_pairs_origin", n))
        if rnd and lrn:
            ok = lrn["TS"] < rnd["TS"]
            out.append(f"- N={n}: learned planner TS {lrn['TS']:.3f} {'<' if ok else '>='} random planning "
                       f"{rnd['TS']:.3f} — claim {'holds' if ok else 'does not hold'}.")
        for other in (rnd, lrn):
            if ind and other:
                ok = other["HD"] > ind["HD"]
                fewer = other["non_partner_close_share"] < ind["non_partner_close_share"]
                out.append(f"- N={n}: {other['method']} HD {other['HD']:.3f} {'>' if ok else '<='} independent "
                           f"pairs {ind['HD']:.3f} ({'holds' if ok else 'does not hold'}); non-partner close share "
                           f"{100 * other['non_partner_close_share']:.3f} % vs {100 * ind['non_partner_close_share']:.3f} % "
                           f"({'fewer' if fewer else 'not fewer'}).")
        for other in (rnd, lrn):
            if origin and other:
                out.append(f"- N={n}: {other['method']} HD {other['HD']:.3f} vs independent pairs at the origin "
                           f"{origin['HD']:.3f}; non-partner close share {100 * other['non_partner_close_share']:.3f} % "
                           f"vs {100 * origin['non_partner_close_share']:.3f} %.")
    for (method, n), k in sorted(modes.items()):
        out.append(f"- N={n}: {method} hip-distance density has {k} mode(s)"
                   + (" (the paper's two: partners, others)." if method == "learned_planner" and k >= 2 else "."))
    return out


def keyframes(episodes, method_label: str, out: Path, seed_index: int = 0) -> Path | None:
    """Paper Fig. 7 style: the first re-grouping of one episode, characters that change partner in colour."""
    pos = np.asarray(episodes.positions[seed_index])  # [T, C, w, 22, 3]
    partner = np.asarray(episodes.partner[seed_index])
    real = np.asarray(episodes.real[seed_index]) > 0
    t, c, w = pos.shape[:3]
    world = np.moveaxis(pos, 1, 0).reshape(c, t * w, 22, 3)[real]
    partner = partner[:, real]
    from experiments.generate import partner_groups

    groups = partner_groups(partner, w)
    changed = np.nonzero((partner[1:] != partner[:-1]).any(axis=1))[0]
    seam = (int(changed[0]) + 1) * w if len(changed) else w
    frames = [max(0, seam - 20), max(0, seam - 10), seam, min(t * w - 1, seam + 10), min(t * w - 1, seam + 25)]
    return viz.keyframe_figure(world, out, frames, groups=groups,
                               title=f"{method_label}: a transition (frames {frames[0]}–{frames[-1]})")


def plot_outputs(results: dict, out: Path, data_jerk: float, n_plot: int) -> None:
    series = {}
    curves = {}
    for (method, n), (metrics, _) in results.items():
        if n != n_plot:
            continue
        edges, hp, ho = EV.hip_histograms(metrics)
        series[LABELS[method]] = (edges, hp + ho)
        curves[LABELS[method]] = EV.seam_curve(metrics)
    if series:
        viz.plot_binned_densities(series, out / "hd_density.png", xlabel=f"hip distance (m), N = {n_plot}",
                                  xmax=6.0)
        half = EV.TS_HALF
        table = {"frames from the seam": np.arange(-half, half + 1), **curves,
                 "data mean jerk": np.full(2 * half + 1, data_jerk)}
        viz.plot_curves(table, out / "ts_curves.png", "frames from the seam", list(curves) + ["data mean jerk"],
                        ylabel="jerk (m / frame³)", title=f"mean jerk around the clip seams, N = {n_plot}")


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(EvaluateConfig, argv, description=__doc__)
    model = pretrained.load_model(config.model)
    apply, net = net_from_model(model)
    data_jerk, data_dir = data_jerk_for(model, config.data_dir, config.cache_dir)
    mesh = None
    if config.devices != 1:
        mesh = sharding.make_mesh(None if config.devices == 0 else config.devices)
        sharding.check_divisible(config.seeds, mesh, "--seeds")
    keys = jax.random.split(jax.random.PRNGKey(config.seed), config.seeds)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, results, timing, modes = [], {}, {}, {}
    n_plot = max(config.characters)
    for n in config.characters:
        for method in config.methods:
            policy = policy_for(method, config.planner)
            keep = n == n_plot and method in ("learned_planner", "random_planning")
            metrics, episodes, compile_s, run_s = run_method(apply, net, method, n, config, policy, keys, mesh, keep)
            row = {"method": method, "characters": n, **EV.summarize(metrics, data_jerk)}
            rows.append(row)
            results[(method, n)] = (metrics, episodes)
            edges, hp, ho = EV.hip_histograms(metrics)
            modes[(method, n)] = EV.count_modes(hp + ho, edges)
            row["hd_modes"] = modes[(method, n)]
            timing.setdefault(method, {})[str(n)] = round(run_s / config.seeds, 3)
            timing.setdefault("compile_s", {})[f"{method}_{n}"] = round(compile_s, 1)
            print(f"{method:18s} N={n:3d}: TS {row['TS']:.4f} AUJ {row['AUJ']:.3f} HD {row['HD']:.3f} ± {row['HD_std']:.3f} "
                  f"close {100 * row['non_partner_close_share']:.3f} % skate {row['foot_skating']:.4f} "
                  f"({run_s:.1f} s run, {compile_s:.1f} s compile)", flush=True)
            if episodes is not None:
                keyframes(episodes, LABELS[method], out / f"transition_keyframes_{method}.png")
    notes = [f"Seeds {config.seeds}, {config.clips} clips an episode ({config.clips - 1} transitions per character), "
             f"{config.ddim_steps} DDIM steps, model `{Path(config.model).name}`, data mean jerk {data_jerk:.4f} "
             f"(held-out windows of `{data_dir}`). TS: peak of the mean jerk curve over ±{EV.TS_HALF} frames around "
             f"every clip seam of every real character (FlowMDM); AUJ: sum of |curve − data mean jerk|; "
             f"TS at re-groupings: the same over seams where the character's partner changes (count in brackets).",
             "", "Claims of the paper, checked:"] + claims(rows, modes)
    (out / "table1.md").write_text(table_markdown(rows, "Table 1: scene methods", notes))
    (out / "table1.json").write_text(json.dumps({"rows": rows, "config": dataclasses.asdict(config)}, indent=2))
    plot_outputs(results, out, data_jerk, n_plot)
    summary = {"seconds_per_seed": timing, "seeds": config.seeds, "devices": sharding.mesh_size(mesh) if mesh else 1,
               "out": str(out)}
    print((out / "table1.md").read_text())
    print(json.dumps(summary))
    return {"rows": rows, **summary}


if __name__ == "__main__":
    run_main(main)
