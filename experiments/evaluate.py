"""Table 1 of the paper on our data, with paired intervals: InterGen, InterGen†, Ours and three controls.

    python -m experiments.evaluate [--seeds 32] [--characters 4 16] [--clips 6] [--planner PATH] --out DIR

Each method runs ``seeds`` episodes per scene size on the SAME seed keys; the episodes of one
(method, size), metrics included, are ONE jit-compiled call, ``vmap`` over the keys. Methods
(``mcia.evaluation.methods``; the paper's names):

- ``InterGen``: independent pairs, each generated in its own canonical frame at the origin, as a
  two-character model places it when it knows nothing of the others;
- ``InterGen†``: the coordinatable space (cross-group guidance on) with random re-groupings;
- ``Ours``: the coordinatable space driven by the learned planner (the shipped one, or ``--planner``);
- ``independent_pairs_grid``: independent pairs started on the grid (hip distance set by the spacing);
- ``keep_partners``: the space with guidance, nobody re-groups (guidance-made jerk without planning);
- ``random_matchings``: the space with random re-groupings among the three matchings only, so that
  every dancer always has a real partner, as under the shipped planner's action set (a fairer chance
  baseline for it than InterGen†, most of whose re-groupings leave someone alone).

Every claim is tested on the paired seeds: the difference of the two methods' statistics and its
95 % seed-bootstrap interval; a claim holds only when the interval excludes 0 on the claimed
side, otherwise it is "not shown". The realism and contact references (the data's FID
Gaussians, capsule radii, mean jerk) are recomputed from the held-out data when it is present
and checked against the model's shipped ``reference.npz``, which is used when it is not.

``--versus-paper`` runs every (method, size) a second time in the paper's configuration
(``space.PAPER_SPACE``: groups one after another, all group slots, 20 DDIM steps) on the same
keys and compares each quality statistic of ``--space`` with it, paired (``versus_paper`` in the
JSON, a table in the markdown): "better" or "worse" when the interval excludes 0, else "no
difference shown".

Writes ``table1.md``, ``table1.json`` (``{"rows": [...], "claims": [...]}``), ``hd_density.png``
(paper Fig. 6), ``ts_curves.png`` (mean jerk around the seams, output and un-blended),
``transition_keyframes_*.png`` and prints, last, one JSON line with the seconds per seed.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from mcia import sharding, viz
from mcia.cli import parse_config, run_main, recorded
from mcia.data.dataset import cache_field
from mcia.diffusion import pretrained
from mcia.evaluation import episodes as EV
from mcia.evaluation import realism as R
from mcia.evaluation import reference as REF
from mcia.evaluation import stats as ST
from mcia.evaluation.methods import METHODS, PAPER_TABLE1, Method, fmt, policy_for, run_method
from mcia.interaction import env as E
from mcia.interaction import scene as SC
from mcia.interaction.space import PAPER_SPACE, SpaceConfig, for_model


SLUGS = {"InterGen": "intergen", "InterGen†": "intergen_dagger", "Ours": "ours",
         "independent_pairs_grid": "independent_pairs_grid", "keep_partners": "keep_partners",
         "random_matchings": "random_matchings"}
FID_RESAMPLES = 1000  # seed resamples of an FID claim (each one a pooled FID per method)


@dataclasses.dataclass(frozen=True)
class EvaluateConfig:
    out: str = "out/evaluate"  # output directory
    seeds: int = 32  # episodes per method and size (the same keys for every method)
    characters: tuple[int, ...] = (4, 16)  # scene sizes
    clips: int = 6  # clips per episode, the first included (clips - 1 transitions per character)
    methods: tuple[Method, ...] = METHODS  # methods to run
    planner: str = "learned"  # the shipped planner, a planner checkpoint, or the rule hold_then_repair[:K] (a reference)
    model: str = str(pretrained.DEFAULT_MODEL_PATH)  # the two-character model
    # Source data for the reference statistics; "" = the model's training data (the shipped
    # reference.npz beside the model when that is absent)
    data: str = ""
    cache: str = cache_field()  # dataset cache directory
    space: SpaceConfig = E.PLANNING_SPACE  # the space the planner was trained in
    spacing: float = SC.PAIR_SPACING  # metres between neighbouring pairs at the start
    # when units re-form, dancers who met count as this many metres farther apart (0: distance alone)
    met_penalty_m: float = SC.MET_PENALTY_M
    # a unit whose dancers stand farther apart than this (m) keeps its grouping, every method (0: no limit)
    reach_m: float = SC.REACH_M
    seed: int = 0  # PRNG seed of the episodes (the same keys for every method)
    devices: int = sharding.devices_field()  # devices the seeds are split over (0 = all available)
    versus_paper: bool = False  # also run in space.PAPER_SPACE and compare every quality statistic, paired
    # the model of the paper configuration's run (--versus-paper); "" = --model. A distilled student
    # (--model, at the steps it was distilled for) is compared with its teacher (here) at 20 steps.
    paper_model: str = ""

    def __post_init__(self):
        unknown = sorted(set(self.methods) - set(METHODS))
        if unknown:
            raise ValueError(f"--methods: unknown {unknown}; known: {list(METHODS)}")
        if self.seeds < 2 or self.clips < 2 or not self.characters or min(self.characters) < 2:
            raise ValueError(f"--seeds >= 2, --clips >= 2 and --characters >= 2 needed, got "
                             f"{self.seeds}, {self.clips}, {self.characters}")
        SC.check_metres(self.met_penalty_m, "--met-penalty-m")
        SC.check_metres(self.reach_m, "--reach-m", " (0: no limit)")


def paper_cell(method: str, key: str) -> str:
    value = PAPER_TABLE1.get(method, {}).get(key)
    return f" ({value:.3f})" if value is not None else ""


def table_markdown(rows: list[dict], claims: list[dict]) -> list[str]:
    lines = ["| method | N | TS ↓ (paper) | TS_raw ↓ | seam jump (m) | HD (m) ↑ (paper) | partner hip (m) | "
             "non-partner < 0.3 m | non-partner contact > 2 cm | foot skating (m/frame) | PFC ↓ | FID_k ↓ | FID_g ↓ | "
             "FID_i ↓ | partner tenure (clips) | distinct partners | with a real partner | seeds |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['method']}{' [paper configuration]' if r.get('space') == 'paper' else ''} | {r['characters']} | "
            f"{fmt(r['TS'])}{paper_cell(r['method'], 'TS')} | {fmt(r['TS_raw'])} | "
            f"{fmt(r['seam_jump_m'])} | {fmt(r['HD'], r['HD_std'])}{paper_cell(r['method'], 'HD')} | "
            f"{fmt(r['partner_hip_distance_m'], r.get('partner_hip_distance_std'))} | {100 * r['non_partner_close_share']:.2f} % | "
            f"{100 * r['contact_depth_share']:.2f} % | {fmt(r['foot_skating'], digits=4)} | {fmt(r['PFC'], digits=2)} | "
            f"{fmt(r['FID_k'], digits=2)} | {fmt(r['FID_g'], digits=2)} | {fmt(r['FID_i'], digits=2)} | "
            f"{fmt(r['partner_tenure_clips'], digits=2)} | {fmt(r['distinct_partners_mean'], digits=2)} | "
            f"{100 * r.get('partnered_share', float('nan')):.0f} % | {r['seeds']} |")
    lines += ["", "| claim | N | difference | 95 % interval | seeds | verdict |", "|---|---|---|---|---|---|"]
    for c in claims:
        lo, hi = c["ci95"]
        lines.append(f"| {c['claim']} | {c['characters']} | {c['difference']:+.4f} | [{lo:+.4f}, {hi:+.4f}] | "
                     f"{c['seeds']} | {ST.verdict(c)} |")
    return lines


# (claim, statistic name, method a, method b, direction): "a <direction> b" on the paired seeds.
CLAIMS = (
    ("TS(Ours) < TS(InterGen†)", "TS", "Ours", "InterGen†", "less"),
    ("TS_raw(Ours) < TS_raw(InterGen†)", "TS_raw", "Ours", "InterGen†", "less"),
    ("TS(Ours) < TS(keep_partners)", "TS", "Ours", "keep_partners", "less"),
    ("TS(Ours) < TS(random_matchings)", "TS", "Ours", "random_matchings", "less"),
    ("HD(Ours) > HD(InterGen)", "HD", "Ours", "InterGen", "greater"),
    ("non-partner close share(Ours) < share(InterGen)", "non_partner_close_share", "Ours", "InterGen", "less"),
    ("non-partner contact share(Ours) < share(InterGen)", "contact_depth_share", "Ours", "InterGen", "less"),
    ("foot skating(Ours) < foot skating(InterGen)", "foot_skating", "Ours", "InterGen", "less"),
    ("FID_k(Ours) < FID_k(InterGen)", "FID_k", "Ours", "InterGen", "less"),
    ("FID_i(Ours) < FID_i(InterGen)", "FID_i", "Ours", "InterGen", "less"),
)
SEED_FIELDS = {"HD": "hip_distance", "non_partner_close_share": "close_share", "contact_depth_share": "contact_share",
               "foot_skating": "foot_skating"}


def paired_entry(text: str, n: int, stat: str, ma, mb, direction: str, fid_reference: dict) -> dict:
    """``stat`` of episode metrics ``ma`` against ``mb`` (the same seeds): its difference and paired
    seed-bootstrap interval (``mcia.evaluation.stats``), as a claim "a <direction> b"."""
    ma, mb = (jax.tree_util.tree_map(np.asarray, m) for m in (ma, mb))
    if stat in ("TS", "TS_raw"):
        field = "jerk_sum" if stat == "TS" else "raw_jerk_sum"
        return ST.statistic_claim(text, n, EV.peak_jerk, (getattr(ma, field), ma.jerk_count),
                                  (getattr(mb, field), mb.jerk_count), direction)
    if stat.startswith("FID_"):
        name = next(k for k in R.FEATURE_SETS if k[0] == stat[-1])
        ref = fid_reference[name]
        return ST.statistic_claim(text, n, lambda c, t, o: EV.pooled_fid(c, t, o, ref), tuple(getattr(ma, name)),
                                  tuple(getattr(mb, name)), direction, resamples=FID_RESAMPLES)
    return ST.claim(text, n, getattr(ma, SEED_FIELDS[stat]), getattr(mb, SEED_FIELDS[stat]), direction)


def claim_entries(results: dict, n: int, fid_reference: dict) -> list[dict]:
    """Every claim of ``CLAIMS`` whose two methods ran at size ``n``: the statistic's difference and
    its paired seed-bootstrap interval (``mcia.evaluation.stats``)."""
    out = []
    for text, stat, a, b, direction in CLAIMS:
        if (a, n) not in results or (b, n) not in results or (stat.startswith("FID_") and not fid_reference):
            continue  # a method did not run, or no FID reference (no FIDs in the rows either)
        out.append(paired_entry(text, n, stat, results[(a, n)][0], results[(b, n)][0], direction, fid_reference))
    return out


# Quality statistics compared with the paper's configuration (all lower-is-better).
VERSUS_PAPER_STATS = ("TS", "TS_raw", "non_partner_close_share", "contact_depth_share", "foot_skating",
                      "FID_k", "FID_g", "FID_i")


def versus_paper_entries(method: str, n: int, ours, paper, fid_reference: dict) -> list[dict]:
    """Each of ``VERSUS_PAPER_STATS``: this space's value minus the paper configuration's, paired over
    the seeds, with ``verdict`` "better" / "worse" (the interval excludes 0) or "no difference shown"."""
    out = []
    for stat in VERSUS_PAPER_STATS:
        if stat.startswith("FID_") and not fid_reference:
            continue
        entry = paired_entry(f"{stat}({method}) vs the paper's configuration", n, stat, ours, paper, "less",
                             fid_reference)
        lo, hi = entry["ci95"]
        entry.update(method=method, statistic=stat,
                     verdict="better" if hi < 0 else "worse" if lo > 0 else "no difference shown")
        out.append(entry)
    return out


def versus_paper_markdown(entries: list[dict], space: SpaceConfig, model: str, paper_model: str) -> list[str]:
    short = lambda path: "/".join(Path(path).parts[-2:])  # noqa: E731  e.g. salsa/model.msgpack
    models = f" (model `{short(model)}` against `{short(paper_model)}`)" if paper_model else ""
    lines = ["", f"## This space ({space.order} order, {space.layout} layout, {space.steps_label}) "
             f"against the paper's ({PAPER_SPACE.order}, {PAPER_SPACE.layout}, {PAPER_SPACE.steps_label})"
             f"{models}",
             "", "Difference = this space − the paper's, on the same seeds (lower is better for every statistic).", "",
             "| method | N | statistic | difference | 95 % interval | verdict |", "|---|---|---|---|---|---|"]
    for e in entries:
        lo, hi = e["ci95"]
        lines.append(f"| {e['method']} | {e['characters']} | {e['statistic']} | {e['difference']:+.4g} | "
                     f"[{lo:+.4g}, {hi:+.4g}] | {e['verdict']} |")
    return lines


def plot_outputs(results: dict, out: Path, data_jerk: float, n_plot: int) -> None:
    series = {}
    curves = {}
    for (method, n), (metrics, _) in results.items():
        if n != n_plot:
            continue
        edges, hp, ho = EV.hip_histograms(metrics)
        series[method] = (edges, hp + ho)
        curves[method] = EV.seam_curve(metrics)
        count = max(float(np.asarray(metrics.jerk_count).sum()), 1.0)
        curves[f"{method} (un-blended)"] = np.asarray(metrics.raw_jerk_sum).sum(axis=0) / count
    if series:
        viz.plot_binned_densities(series, out / "hd_density.png", xlabel=f"hip distance (m), N = {n_plot}",
                                  xmax=6.0)
        half = EV.TS_HALF
        table = {"frames from the seam": np.arange(-half, half + 1), **curves,
                 "data mean jerk": np.full(2 * half + 1, data_jerk)}
        viz.plot_curves(table, out / "ts_curves.png", "frames from the seam", list(curves) + ["data mean jerk"],
                        ylabel="jerk (m / frame³)", title=f"mean jerk around the clip seams, N = {n_plot}")


def reference_notes(ref: dict, where: str) -> list[str]:
    return [f"Reference statistics: {where}; {int(ref['windows'])} windows, their last {int(ref['frames'])} frames "
            f"(a clip's generated part). The data: mean jerk {float(ref['data_mean_jerk']):.4f}, foot skating "
            f"{float(ref['data_foot_skating']):.4f} m/frame, PFC {float(ref['data_pfc']):.2f}, partner hip distance "
            f"{float(ref['data_partner_hip_distance_m']):.3f} m, partner capsule contact > 2 cm "
            f"{100 * float(ref['data_partner_contact_share']):.2f} % of frames; FID floor (two halves of the real "
            f"windows): FID_k {float(ref['floor_FID_k']):.2f}, FID_g {float(ref['floor_FID_g']):.2f}, "
            f"FID_i {float(ref['floor_FID_i']):.2f}."]


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(EvaluateConfig, argv, description=__doc__)
    sharding.maybe_initialize_distributed()  # before anything else touches the devices
    t_start = time.time()
    model = pretrained.load_model(config.model)
    config = dataclasses.replace(config, space=for_model(model, config.space, config.model))
    net = model.net()
    paper_net = pretrained.load_model(config.paper_model).net() if config.paper_model else net
    ref, ref_where = REF.reference_for(config.model, model, config.space.new, config.data, config.cache)
    data_jerk = float(ref["data_mean_jerk"])
    fid_reference = REF.feature_stats(ref)
    mesh = sharding.make_mesh(config.devices or None)
    sharding.check_divisible(config.seeds, mesh, "--seeds")
    keys = jax.random.split(jax.random.PRNGKey(config.seed), config.seeds)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, results, timing, modes, versus = [], {}, {}, {}, []
    n_plot = max(config.characters)
    for n in config.characters:
        for method in config.methods:
            policy = policy_for(method, config.planner, config.reach_m)
            keep = n == n_plot and method in ("Ours", "InterGen†")
            metrics, episodes, compile_s, run_s = run_method(net, method, n, config.clips, config.space, config.spacing,
                                                             policy, keys, mesh, keep, radii=ref["bone_radii"],
                                                             met_penalty_m=config.met_penalty_m, reach_m=config.reach_m)
            row = {"method": method, "characters": n, **EV.summarize(metrics, data_jerk, fid_reference),
                   "paper": PAPER_TABLE1.get(method)}
            rows.append(row)
            results[(method, n)] = (metrics, None)
            edges, hp, ho = EV.hip_histograms(metrics)
            modes[(method, n)] = EV.count_modes(hp + ho, edges)
            row["hd_modes"] = modes[(method, n)]
            timing.setdefault(method, {})[str(n)] = round(run_s / config.seeds, 3)
            timing.setdefault("compile_s", {})[f"{method}_{n}"] = round(compile_s, 1)
            print(f"{method:22s} N={n:3d}: TS {row['TS']:.4f} TS_raw {row['TS_raw']:.4f} jump {row['seam_jump_m']:.3f} "
                  f"HD {row['HD']:.3f} close {100 * row['non_partner_close_share']:.2f} % contact "
                  f"{100 * row['contact_depth_share']:.2f} % skate {row['foot_skating']:.4f} PFC {row['PFC']:.2f} "
                  f"FID_k {row['FID_k']:.2f} FID_g {row['FID_g']:.2f} FID_i {row['FID_i']:.2f} "
                  f"({run_s:.1f} s run, {compile_s:.1f} s compile)", flush=True)
            if episodes is not None:
                viz.transition_keyframes(episodes, method, out / f"transition_keyframes_{SLUGS[method]}.png")
            del episodes
            if config.versus_paper:
                paper, _, compile_s, run_s = run_method(paper_net, method, n, config.clips, PAPER_SPACE, config.spacing,
                                                        policy, keys, mesh, False, radii=ref["bone_radii"],
                                                        met_penalty_m=config.met_penalty_m, reach_m=config.reach_m)
                rows.append({"method": method, "characters": n, "space": "paper",
                             **EV.summarize(paper, data_jerk, fid_reference)})
                timing.setdefault(f"{method} (paper configuration)", {})[str(n)] = round(run_s / config.seeds, 3)
                versus.extend(versus_paper_entries(method, n, metrics, paper, fid_reference))
                print(f"{'':22s} paper configuration: " + ", ".join(
                    f"{e['statistic']} {e['difference']:+.4g} [{e['ci95'][0]:+.4g}, {e['ci95'][1]:+.4g}] {e['verdict']}"
                    for e in versus if e["method"] == method and e["characters"] == n) +
                      f" ({run_s:.1f} s run)", flush=True)
    claims = [c for n in config.characters for c in claim_entries(results, n, fid_reference)]
    notes = [f"Seeds {config.seeds} (the same keys for every method), {config.clips} clips an episode "
             f"({config.clips - 1} transitions per character), {config.space.steps_label}, "
             f"{'no reach limit' if config.reach_m <= 0 else f'a unit farther apart than {config.reach_m:g} m keeps its grouping'}"
             f"{'' if config.space.guidance.enabled else ', cross-group guidance off for every method (--no-guidance)'}, model "
             f"`{Path(config.model).name}`. In brackets: the paper's Table 1 (one number per method, size not stated).",
             "",
             f"TS: peak of the mean jerk curve over ±{EV.TS_HALF} frames around every clip seam of every real character "
             "(FlowMDM), on the output; TS_raw: the same on the motion as the model made it, before seam blending; "
             "seam jump: the pelvis step from the last observed frame to the first generated one, before blending. "
             "HD: mean hip distance of all real pairs (± std over seeds); partner hip: of partners only (± std over seeds). "
             "Non-partner contact: (character, frame) samples whose capsule body (21 bones, radii scaled to the data's "
             "bodies) is more than 2 cm inside a non-partner's. PFC: EDGE's physical foot contact score (×10⁴) per "
             "one-clip window. FID_k / FID_g / FID_i: Fréchet distance of kinetic / geometric / interaction features "
             "of one-clip windows to the held-out data's, normalised by the data's statistics (Bailando). "
             "Partner tenure: clips a partnership lasts; distinct partners: per character per episode; with a real "
             "partner: the share of (clip, character) samples danced with a real partner, not a virtual one.",
             "",
             "Claims: the difference of the two methods' statistics on the same seeds and its 95 % seed-bootstrap "
             "interval; a claim holds only when the interval excludes 0 on the claimed side, else it is not shown.",
             ""] + reference_notes(ref, ref_where)
    modes_line = ", ".join(f"{m} N={n}: {k}" for (m, n), k in sorted(modes.items()))
    notes += ["", f"Hip-distance density modes (the paper: two for Ours, partners and others): {modes_line}."]
    body = table_markdown(rows, claims)
    if versus:
        body += versus_paper_markdown(versus, config.space, config.model, config.paper_model)
    driver = [] if config.planner == "learned" else [f"`Ours` is driven by `--planner {config.planner}`, not the shipped planner.", ""]
    text = "\n".join(["# Table 1: scene methods", ""] + driver + body + [""] + notes) + "\n"
    (out / "table1.md").write_text(text)
    reference_summary = {k: float(ref[k]) for k in REF.SCALARS}
    (out / "table1.json").write_text(json.dumps({"rows": rows, "claims": claims, "versus_paper": versus,
                                                 "reference": reference_summary,
                                                 "reference_source": ref_where,
                                                 "config": recorded(config)}, indent=2))
    plot_outputs(results, out, data_jerk, n_plot)
    summary = {"seconds_per_seed": timing, "seeds": config.seeds, "devices": sharding.mesh_size(mesh) if mesh else 1,
               "total_s": round(time.time() - t_start, 1), "out": str(out)}
    print(text)
    print(json.dumps(summary))
    return {"rows": rows, "claims": claims, **summary}


if __name__ == "__main__":
    run_main(main)
