"""Batched evaluation of scene methods (SPEC §6): many seeds of one method in one compiled call.

An *episode* is a scene started on the grid (:func:`mcia.interaction.scene.start_scene`) and
rolled out under a policy for ``clips - 1`` more clips; :func:`episode_metrics` reduces it to
the paper's numbers. :func:`make_evaluator` returns ``jit(vmap(episode -> metrics))`` over seed
keys, so the whole batch of seeds of one method is one call (optionally split over a device mesh).

Transition smoothness follows FlowMDM: the per-frame jerk curve (:func:`jerk_curve`) of every
real character is cut out around every clip seam (``TS_HALF`` jerk entries either side of the
entry centred on the seam), averaged over all transitions, and TS is the peak of that mean
curve; AUJ is the sum over the window of ``|mean curve - data mean jerk|``. Seams where a
character's partner changes are also averaged on their own (``TS_regroup``), and so are the others,
where a character keeps its partner (``TS_kept``).

Seam blending makes every output seam smooth whatever the planner chose, so the same numbers are
also taken on the motion as the model made it (``raw_positions``: every clip before blending):
``TS_raw`` / ``AUJ_raw``; per seam, the pelvis jump (3-D, last observed frame -> first generated
frame as made) and the blend offset (how far blending moved that first frame). Realism
(:mod:`mcia.evaluation.realism`: per-clip feature moments for FID_k / FID_g / FID_i, EDGE's
PFC) and capsule body contact (:mod:`mcia.evaluation.contact`) are in the same compiled call;
the FIDs are finished on host from the pooled moments against the reference statistics
(:mod:`mcia.evaluation.reference`).
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mcia import representation as rep
from mcia import sharding
from mcia.data.skeleton import PELVIS
from mcia.evaluation import contact as CT
from mcia.evaluation import motion_metrics as mm
from mcia.evaluation import realism as R
from mcia.evaluation import scene_metrics as sm
from mcia.interaction import scene as SC
from mcia.interaction.space import SpaceConfig

TS_HALF = 15  # jerk entries each side of the seam: a one-second window at 30 fps
HIST_MAX_M = 8.0
HIST_BINS = 160


class EpisodeMetrics(NamedTuple):
    """One episode's numbers (a batch of them has a leading seed axis)."""

    hip_distance: jax.Array  # [] metres (SPEC §6 HD)
    close_share: jax.Array  # [] non-partner (pair, frame) samples under 0.3 m
    foot_skating: jax.Array  # [] m/frame, mean over real characters
    jerk_sum: jax.Array  # [2 TS_HALF + 1] sum of seam-centred jerk curves over transitions
    jerk_count: jax.Array  # [] transitions summed
    regroup_jerk_sum: jax.Array  # [2 TS_HALF + 1] the same over seams with a partner change
    regroup_count: jax.Array  # []
    mean_jerk: jax.Array  # [] mean jerk of every real frame (not only at seams)
    hist_partner: jax.Array  # [HIST_BINS] hip-distance samples of partners (pairs x frames)
    hist_other: jax.Array  # [HIST_BINS] of non-partners
    new_pairs: jax.Array  # [] pairs formed that did not exist in the clip before
    raw_jerk_sum: jax.Array  # [2 TS_HALF + 1] jerk_sum of the un-blended motion
    seam_jump: jax.Array  # [] sum over transitions of the raw pelvis jump at the seam (m)
    blend_offset: jax.Array  # [] sum over transitions of the blend offset of the first frame (m)
    partner_hip_distance: jax.Array  # [] mean over partnered (pair, frame) samples (m)
    partner_tenure: jax.Array  # [] clips a partnership lasts, mean over real characters
    distinct_partners: jax.Array  # [] partners a real character had, mean
    partnered_share: jax.Array  # [] real (clip, character) samples danced with a real partner (not a virtual one)
    pfc: jax.Array  # [] EDGE's PFC, mean over real (clip, character) windows
    contact_share: jax.Array  # [] (character, frame) samples deeper than 2 cm into a non-partner
    contact_depth: jax.Array  # [] their mean depth (m)
    partner_contact_share: jax.Array  # [] the same against the partner
    partner_contact_depth: jax.Array  # []
    kinetic: R.Moments  # feature moments of the real (clip, character) windows
    geometric: R.Moments
    interaction: R.Moments  # of the real partner pairs of each clip


def clip_major(positions: jax.Array) -> jax.Array:
    """``[T, C, w, 22, 3]`` -> ``[C, T w, 22, 3]`` (each character's frames in order)."""
    t, c, w = positions.shape[:3]
    return jnp.moveaxis(positions, 1, 0).reshape(c, t * w, positions.shape[3], 3)


def seam_steps(positions: jax.Array, raw_positions: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per seam (clips 1 .. T-1) and character, metres: the pelvis jump from the last observed
    frame (the previous clip's output) to the first generated frame as the model made it, and
    the blend offset (the output's first frame minus the raw one). ``[T, C, w, 22, 3]`` twice ->
    (``[T - 1, C]``, ``[T - 1, C]``)."""
    last = positions[:-1, :, -1, PELVIS]
    first_raw, first_out = raw_positions[1:, :, 0, PELVIS], positions[1:, :, 0, PELVIS]
    norm = lambda x: jnp.sqrt(jnp.sum(x * x, axis=-1))  # noqa: E731
    return norm(first_raw - last), norm(first_out - first_raw)


def partner_tenure(partner: jax.Array, r_clip: jax.Array) -> tuple[jax.Array, jax.Array]:
    """partner ``[T, C]``, real ``[T, C]`` -> (clips per partnership ``[C]``: real clips over
    1 + partner changes; distinct partners ``[C]``)."""
    c = partner.shape[1]
    changes = jnp.sum((partner[1:] != partner[:-1]) * r_clip[1:] * r_clip[:-1], axis=0)
    tenure = jnp.sum(r_clip, axis=0) / (1.0 + changes)
    had = (partner[:, :, None] == jnp.arange(c)[None, None, :]) & (r_clip[:, :, None] > 0)  # [T, C, C]
    return tenure, jnp.sum(jnp.any(had, axis=0), axis=-1).astype(jnp.float32)


def partnered_share(partner: jax.Array, r_clip: jax.Array) -> jax.Array:
    """The share of real (clip, character) samples whose partner is a real character (the rest
    dance alone beside a virtual partner). partner, real ``[T, C]`` -> ``[]``."""
    mate_real = jnp.take_along_axis(r_clip, jnp.maximum(partner, 0), axis=1) * (partner >= 0)
    return jnp.sum(mate_real * r_clip) / jnp.maximum(jnp.sum(r_clip), 1.0)


def window_moments(positions: jax.Array, partner: jax.Array, r_clip: jax.Array) -> dict[str, R.Moments]:
    """Feature moments of an episode's clips: kinetic and geometric over the real (clip,
    character) windows, interaction over each clip's real partner pairs (each pair once).
    positions ``[T, C, w, 22, 3]``, partner and real ``[T, C]``."""
    t, c = partner.shape
    people = positions.reshape(t * c, *positions.shape[2:])
    w_people = r_clip.reshape(-1)
    mate = jnp.maximum(partner, 0)
    other = jnp.take_along_axis(positions, mate[:, :, None, None, None], axis=1)  # [T, C, w, 22, 3]
    pairs = jnp.stack([positions, other], axis=2).reshape(t * c, 2, *positions.shape[2:])
    w_pairs = ((partner > jnp.arange(c)[None]) * r_clip * jnp.take_along_axis(r_clip, mate, axis=1)).reshape(-1)
    return {"kinetic": R.moment_sums(R.kinetic_features(people), w_people),
            "geometric": R.moment_sums(R.geometric_features(people), w_people),
            "interaction": R.moment_sums(R.interaction_features(pairs), w_pairs)}


def seam_windows(curve: jax.Array, seams: jax.Array, half: int = TS_HALF) -> jax.Array:
    """Jerk curve ``[C, F - 3]`` around seams ``[S]`` (first frame of a new clip) -> ``[S, C, 2 half + 1]``.

    Entry ``f`` of the curve covers frames ``f .. f + 3``; the one centred on the seam between
    frames ``s - 1`` and ``s`` is ``f = s - 2``. Out-of-range entries are clamped (callers keep
    ``half`` small enough that they are not used).
    """
    chex.assert_rank(curve, 2)
    offsets = jnp.arange(-half, half + 1)
    idx = jnp.clip(seams[:, None] - 2 + offsets[None, :], 0, curve.shape[1] - 1)  # [S, 2h+1]
    return jnp.moveaxis(curve[:, idx], 1, 0)  # [S, C, 2h+1]


def episode_metrics(positions: jax.Array, partner: jax.Array, real: jax.Array, half: int = TS_HALF,
                    raw_positions: jax.Array | None = None, radii: jax.Array | None = None) -> EpisodeMetrics:
    """Metrics of one episode.

    Args:
      positions: ``[T, C, w, 22, 3]`` world joint positions of each clip's new frames.
      raw_positions: the same before seam blending (None: the output, i.e. no blending).
      radii: ``[21]`` capsule radii (``reference["bone_radii"]``; None: the nominal body's).
      partner: ``[T, C]`` partner slot during each clip (-1 single).
      real: ``[C]`` 1 for real characters (imaginary slots are never measured), or ``[T, C]``
        per clip when characters join during the episode (a seam counts for a character real in
        both clips around it; a frame for the characters real in its clip).
    """
    chex.assert_rank(positions, 5)
    t, c, w = positions.shape[:3]
    chex.assert_shape(partner, (t, c))
    if real.shape not in ((c,), (t, c)):
        raise ValueError(f"episode_metrics: real must be [{c}] or [{t}, {c}], got {real.shape}")
    if 2 * half + 4 > 2 * w or t < 2:
        raise ValueError(f"episode_metrics: need >= 2 clips of > {half + 2} frames, got {t} clips of {w}")
    raw_positions = positions if raw_positions is None else raw_positions
    chex.assert_equal_shape([positions, raw_positions])
    radii = jnp.asarray(CT.NOMINAL_RADII_M if radii is None else radii, positions.dtype)
    world = clip_major(positions)  # [C, F, 22, 3]
    frame_partner = jnp.repeat(partner, w, axis=0)  # [F, C]
    r_clip = jnp.broadcast_to((real > 0).astype(jnp.float32), (t, c))  # [T, C]
    r_frame = jnp.repeat(r_clip, w, axis=0).T  # [C, F]
    curve = mm.jerk_curve(world)  # [C, F - 3]
    d, is_partner, pair_w = sm.distance_samples(world, frame_partner, r_frame.T)  # [C, C, F] each
    other_w = pair_w * (1.0 - is_partner)
    bins = jnp.linspace(0.0, HIST_MAX_M, HIST_BINS + 1)
    hist = lambda m: jnp.histogram(jnp.clip(d, 0.0, HIST_MAX_M - 1e-6), bins=bins, weights=m)[0]  # noqa: E731
    frames_real = jnp.sum(r_frame, axis=1)  # [C]
    skate = mm.foot_skating(world)  # [C] over all frames; weighted by real frames below
    in_all = (frames_real > 0).astype(jnp.float32)
    jerk_real = jnp.sum(jnp.pad(curve, ((0, 0), (0, 3))) * r_frame, axis=1) / jnp.maximum(frames_real, 1.0)
    partnered = pair_w * is_partner
    tenure, distinct = partner_tenure(partner, r_clip)
    pfc = R.physical_foot_contact(positions)  # [T, C]
    moments = window_moments(positions, partner, r_clip)
    real_mean = lambda x: jnp.sum(x * in_all) / jnp.maximum(jnp.sum(in_all), 1.0)  # noqa: E731
    return EpisodeMetrics(
        hip_distance=sm.hip_distance(world, r_frame.T),
        close_share=sm.non_partner_close_share(world, frame_partner, r_frame.T),
        foot_skating=jnp.sum(skate * in_all) / jnp.maximum(jnp.sum(in_all), 1.0),
        **_seam_metrics(curve, positions, raw_positions, partner, r_clip, half),
        mean_jerk=jnp.sum(jerk_real * in_all) / jnp.maximum(jnp.sum(in_all), 1.0),
        hist_partner=hist(pair_w * is_partner),
        hist_other=hist(other_w),
        new_pairs=sm.new_pairs(partner, r_clip[-1]).astype(jnp.float32),
        partner_hip_distance=jnp.sum(d * partnered) / jnp.maximum(jnp.sum(partnered), 1.0),
        partner_tenure=real_mean(tenure),
        distinct_partners=real_mean(distinct),
        partnered_share=partnered_share(partner, r_clip),
        pfc=jnp.sum(pfc * r_clip) / jnp.maximum(jnp.sum(r_clip), 1.0),
        **_contact_metrics(world, frame_partner, r_frame.T, radii),
        **moments,
    )


def _seam_metrics(curve: jax.Array, positions: jax.Array, raw_positions: jax.Array, partner: jax.Array,
                  r_clip: jax.Array, half: int) -> dict:
    """The seam fields of :class:`EpisodeMetrics`: seam-centred jerk sums of the output (``curve
    [C, F - 3]``) and of the un-blended motion, over all seams and over re-grouping seams, and the
    raw pelvis jump and blend offset summed over transitions. positions ``[T, C, w, 22, 3]``."""
    t, _, w = positions.shape[:3]
    seams = jnp.arange(1, t) * w  # [T - 1]
    windows = seam_windows(curve, seams, half)  # [T - 1, C, 2h+1]
    raw_windows = seam_windows(mm.jerk_curve(clip_major(raw_positions)), seams, half)
    weight = r_clip[1:] * r_clip[:-1]  # [T - 1, C] a seam counts for a character real on both sides
    changed = (partner[1:] != partner[:-1]).astype(jnp.float32) * weight
    jump, offset = seam_steps(positions, raw_positions)
    return {"jerk_sum": jnp.einsum("sc,sck->k", weight, windows), "jerk_count": jnp.sum(weight),
            "regroup_jerk_sum": jnp.einsum("sc,sck->k", changed, windows), "regroup_count": jnp.sum(changed),
            "raw_jerk_sum": jnp.einsum("sc,sck->k", weight, raw_windows), "seam_jump": jnp.sum(weight * jump),
            "blend_offset": jnp.sum(weight * offset)}


def _contact_metrics(world: jax.Array, frame_partner: jax.Array, real: jax.Array, radii: jax.Array) -> dict:
    """The capsule-contact fields of :class:`EpisodeMetrics` for ``world [C, F, 22, 3]``,
    per-frame partners ``[F, C]`` and realness ``[F, C]``."""
    depths = CT.scene_contact(world, frame_partner, real, radii)
    share, depth = CT.contact_summary(depths.non_partner, depths.non_partner_weight)
    partner_share, partner_depth = CT.contact_summary(depths.partner, depths.partner_weight)
    return {"contact_share": share, "contact_depth": depth, "partner_contact_share": partner_share,
            "partner_contact_depth": partner_depth}


class Episode(NamedTuple):
    positions: jax.Array  # [T, C, w, 22, 3]
    partner: jax.Array  # [T, C]
    real: jax.Array  # [C]
    raw_positions: jax.Array  # [T, C, w, 22, 3] the same before seam blending (as the model made them)


def run_episode(net, key: jax.Array, characters: int, clips: int, policy, config: SpaceConfig,
                capacity: int | None = None, spacing: float = SC.PAIR_SPACING, facing: str = "random",
                mesh=None, met_penalty_m: float = SC.MET_PENALTY_M, reach_m: float = SC.REACH_M) -> Episode:
    """One episode of ``clips`` clips (the first generated unobserved on the grid). Pure in
    ``key``; ``policy`` is ``(key, scene) -> actions [U]``; ``met_penalty_m``: how units re-form
    (:func:`mcia.interaction.scene.form_units`); ``reach_m``: beyond it a unit keeps its grouping
    (:func:`mcia.interaction.scene.out_of_reach`)."""
    if clips < 2:
        raise ValueError(f"an episode needs at least 2 clips (one transition), got {clips}")
    k_start, k_roll = jax.random.split(key)
    scene, first = SC.start_scene(net, k_start, characters, config, capacity, spacing, facing)
    scene, rest = SC.rollout(net, k_roll, scene, clips - 1, policy, config, mesh=mesh, met_penalty_m=met_penalty_m,
                             reach_m=reach_m)
    both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b], axis=0), first, rest)
    return Episode(both.positions, both.partner, scene.real, both.raw_positions)


def make_evaluator(characters: int, clips: int, policy, config: SpaceConfig, capacity: int | None = None,
                   spacing: float = SC.PAIR_SPACING, facing: str = "random", half: int = TS_HALF,
                   keep_episodes: bool = False, mesh=None, radii=None, met_penalty_m: float = SC.MET_PENALTY_M,
                   reach_m: float = SC.REACH_M):
    """``evaluate(net, keys [K]) -> EpisodeMetrics`` with a leading ``[K]`` axis (and the
    episodes when ``keep_episodes``): one ``jit`` of ``vmap`` over seeds, metrics included.
    With a ``mesh`` the seed axis is split over its devices (K must be a multiple of the device
    count). ``radii``: ``[21]`` capsule radii of the contact metric (None: nominal)."""
    radii = None if radii is None else np.asarray(radii, np.float32)

    def one(net, key):
        ep = run_episode(net, key, characters, clips, policy, config, capacity, spacing, facing,
                         met_penalty_m=met_penalty_m, reach_m=reach_m)
        metrics = episode_metrics(ep.positions, ep.partner, ep.real, half, ep.raw_positions, radii)
        return (metrics, ep) if keep_episodes else metrics

    batched = jax.vmap(one, in_axes=(None, 0))
    if mesh is None or sharding.mesh_size(mesh) == 1:
        return jax.jit(batched)

    def split(net, keys):
        return sharding.constrain_batch(batched(net, sharding.constrain_batch(keys, mesh)), mesh)

    return jax.jit(split)


# ----------------------------------------------------------------------------- summaries


def data_mean_jerk(windows: np.ndarray, valid: np.ndarray | None = None) -> float:
    """The data's mean jerk (the AUJ reference): mean of :func:`jerk_curve` over the real frames
    of dataset windows ``[M, 2, W, 262]`` (windows with padded frames, ``valid [M, W]``, are
    left out)."""
    windows = np.asarray(windows)
    if valid is not None:
        windows = windows[np.asarray(valid).min(axis=1) > 0]
    if len(windows) == 0:
        raise ValueError("data_mean_jerk: no complete windows")
    pos = rep.features_to_positions(jnp.asarray(windows))  # [M, 2, W, 22, 3]
    return float(jnp.mean(mm.jerk_curve(pos)))


def peak_jerk(jerk_sum, jerk_count) -> float:
    """TS of seeds: the peak of their mean seam curve, ``jerk_sum [K, L]``, ``jerk_count [K]``."""
    return float((np.sum(jerk_sum, axis=0) / max(float(np.sum(jerk_count)), 1.0)).max())


def pooled_fid(count, total, outer, reference: R.GaussianStats) -> float:
    """FID of seeds' pooled feature moments (``[K]``, ``[K, D]``, ``[K, D, D]``) against a reference."""
    return R.fid(R.stats_from_moments(R.Moments(count, total, outer)), reference)


def summarize(metrics: EpisodeMetrics, data_jerk: float, fid_reference: dict | None = None) -> dict:
    """A Table 1 row's numbers from a batch of episodes (leading seed axis).

    TS is the peak of the mean seam curve over all transitions of all seeds; TS_std the std of
    the per-seed peaks. HD, the partner hip distance, the close share and foot skating are means over seeds
    (HD_std, partner_hip_distance_std: their std over seeds).
    TS_raw / AUJ_raw the same on the un-blended motion; seam_jump_m and blend_offset_m means over
    transitions. ``fid_reference``: ``{feature set: GaussianStats}`` (``reference.feature_stats``)
    for FID_k / FID_g / FID_i of the pooled windows (None: no FIDs).
    """
    m = jax.tree_util.tree_map(np.asarray, metrics)
    k = m.hip_distance.shape[0]
    mean_curve = m.jerk_sum.sum(axis=0) / max(m.jerk_count.sum(), 1.0)
    raw_curve = m.raw_jerk_sum.sum(axis=0) / max(m.jerk_count.sum(), 1.0)
    per_seed = m.jerk_sum / np.maximum(m.jerk_count[:, None], 1.0)
    regroup = m.regroup_count.sum()
    transitions = max(float(m.jerk_count.sum()), 1.0)
    fids = {f"FID_{name[0]}": (pooled_fid(*getattr(m, name), fid_reference[name]) if fid_reference else None)
            for name in R.FEATURE_SETS}
    row = {
        "TS": float(mean_curve.max()),
        "TS_std": float(per_seed.max(axis=1).std()),
        "TS_raw": float(raw_curve.max()),
        "AUJ": float(np.abs(mean_curve - data_jerk).sum()),
        "AUJ_raw": float(np.abs(raw_curve - data_jerk).sum()),
        "seam_jump_m": float(m.seam_jump.sum() / transitions),
        "blend_offset_m": float(m.blend_offset.sum() / transitions),
        "HD": float(m.hip_distance.mean()),
        "HD_std": float(m.hip_distance.std()),
        "non_partner_close_share": float(m.close_share.mean()),
        "foot_skating": float(m.foot_skating.mean()),
        "TS_regroup": float((m.regroup_jerk_sum.sum(axis=0) / regroup).max()) if regroup > 0 else None,
        "TS_kept": (float(((m.jerk_sum - m.regroup_jerk_sum).sum(axis=0) / (transitions - regroup)).max())
                    if transitions - regroup > 0.5 else None),
        "regroup_transitions": int(regroup),
        "new_pairs_per_episode": float(m.new_pairs.mean()),
        "mean_jerk": float(m.mean_jerk.mean()),
        "data_mean_jerk": float(data_jerk),
        "contact_depth_share": float(m.contact_share.mean()),
        "contact_depth_mean_m": float(m.contact_depth.mean()),
        "partner_contact_depth_share": float(m.partner_contact_share.mean()),
        "partner_contact_depth_mean_m": float(m.partner_contact_depth.mean()),
        "partner_hip_distance_m": float(m.partner_hip_distance.mean()),
        "partner_hip_distance_std": float(m.partner_hip_distance.std()),
        "partner_tenure_clips": float(m.partner_tenure.mean()),
        "distinct_partners_mean": float(m.distinct_partners.mean()),
        "partnered_share": float(m.partnered_share.mean()),
        "PFC": float(m.pfc.mean()),
        **fids,
        "seeds": int(k),
    }
    return row


def seam_curve(metrics: EpisodeMetrics) -> np.ndarray:
    """The mean seam-centred jerk curve ``[2 TS_HALF + 1]`` over all transitions of all seeds."""
    return np.asarray(metrics.jerk_sum).sum(axis=0) / max(float(np.asarray(metrics.jerk_count).sum()), 1.0)


def hip_histograms(metrics: EpisodeMetrics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> (bin edges ``[B + 1]``, partner counts ``[B]``, non-partner counts ``[B]``) over all seeds."""
    edges = np.linspace(0.0, HIST_MAX_M, HIST_BINS + 1)
    return edges, np.asarray(metrics.hist_partner).sum(axis=0), np.asarray(metrics.hist_other).sum(axis=0)


def count_modes(counts: np.ndarray, edges: np.ndarray, smooth_m: float = 0.15, min_share: float = 0.05) -> int:
    """Modes of a histogram: local maxima of its Gaussian-smoothed density that hold at least
    ``min_share`` of the peak height and are separated by a dip below 80 % of the lower one."""
    width = edges[1] - edges[0]
    sigma = smooth_m / width
    x = np.arange(-int(4 * sigma) - 1, int(4 * sigma) + 2)
    kernel = np.exp(-0.5 * (x / sigma) ** 2)
    density = np.convolve(counts.astype(np.float64), kernel / kernel.sum(), mode="same")
    if density.max() <= 0:
        return 0
    peaks = [i for i in range(1, len(density) - 1)
             if density[i] >= density[i - 1] and density[i] > density[i + 1] and density[i] >= min_share * density.max()]
    modes = []
    for p in peaks:
        if modes and density[modes[-1]:p + 1].min() > 0.8 * min(density[modes[-1]], density[p]):
            if density[p] > density[modes[-1]]:
                modes[-1] = p
            continue
        modes.append(p)
    return len(modes)
