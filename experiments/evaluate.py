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

import jax
import numpy as np

from mcia import sharding, viz
from mcia.cli import parse_config, run_main
from mcia.data.dataset import cache_field
from mcia.diffusion import pretrained
from mcia.evaluation import episodes as EV
from mcia.evaluation.methods import METHODS, Method, data_jerk_for, fmt, policy_for, run_method
from mcia.interaction import env as E
from mcia.interaction import scene as SC
from mcia.interaction.space import SpaceConfig


LABELS = {"independent_pairs": "independent pairs", "independent_pairs_origin": "independent pairs (at the origin)",
          "random_planning": "random planning", "learned_planner": "learned planner"}


@dataclasses.dataclass(frozen=True)
class EvaluateConfig:
    out: str = "out/evaluate"  # output directory
    seeds: int = 32  # episodes per method and size (the same keys for every method)
    characters: tuple[int, ...] = (4, 16)  # scene sizes
    clips: int = 6  # clips per episode, the first included (clips - 1 transitions per character)
    methods: tuple[Method, ...] = METHODS  # methods to run
    planner: str = "learned"  # the shipped planner, or a planner checkpoint
    model: str = str(pretrained.DEFAULT_MODEL_PATH)  # the two-character model
    # Source data for the data's mean jerk; "" = the model's training data
    data: str = ""
    cache: str = cache_field()  # dataset cache directory
    space: SpaceConfig = E.PLANNING_SPACE  # the space the planner was trained in
    spacing: float = SC.PAIR_SPACING  # metres between neighbouring pairs at the start
    seed: int = 0  # PRNG seed of the episodes (the same keys for every method)
    devices: int = sharding.devices_field()  # devices the seeds are split over (0 = all available)

    def __post_init__(self):
        unknown = sorted(set(self.methods) - set(METHODS))
        if unknown:
            raise ValueError(f"--methods: unknown {unknown}; known: {list(METHODS)}")
        if self.seeds < 1 or self.clips < 2 or not self.characters or min(self.characters) < 2:
            raise ValueError(f"--seeds >= 1, --clips >= 2 and --characters >= 2 needed, got "
                             f"{self.seeds}, {self.clips}, {self.characters}")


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
    net = model.net()
    data_jerk, data_dir = data_jerk_for(model, config.data, config.cache)
    mesh = sharding.make_mesh(config.devices or None)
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
            metrics, episodes, compile_s, run_s = run_method(net, method, n, config.clips, config.space, config.spacing,
                                                             policy, keys, mesh, keep)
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
                viz.transition_keyframes(episodes, LABELS[method], out / f"transition_keyframes_{method}.png")
    notes = [f"Seeds {config.seeds}, {config.clips} clips an episode ({config.clips - 1} transitions per character), "
             f"{config.space.sampler.num_steps} DDIM steps, model `{Path(config.model).name}`, data mean jerk {data_jerk:.4f} "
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
