"""Evaluation metrics on hand-made cases, and the batched (vmapped) evaluation against a loop."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcia import representation as rep
from mcia.diffusion.sampler import SamplerConfig
from mcia.evaluation import episodes as EV
from mcia.interaction import scene as SC
from mcia.diffusion.net import make_net
from mcia.interaction import space as S
from mcia.interaction.guidance import GuidanceConfig

W_NEW = 8


def _static_bodies(origins, frames):
    """``[C, frames, 22, 3]``: a fixed body standing at each (x, z) origin."""
    rng = np.random.default_rng(0)
    body = rng.normal(scale=0.2, size=(22, 3)).astype(np.float32)
    body[:, 1] += 1.0
    body[0] = [0.0, 0.9, 0.0]  # the pelvis is the hip point measured
    out = np.stack([body + np.array([x, 0.0, z], np.float32) for x, z in origins])
    return np.repeat(out[:, None], frames, axis=1)


def _clips(world, w=W_NEW):
    """``[C, T w, 22, 3]`` -> ``[T, C, w, 22, 3]``."""
    c, f = world.shape[:2]
    return jnp.asarray(np.moveaxis(world.reshape(c, f // w, w, 22, 3), 1, 0))


@pytest.mark.parametrize("variant", [lambda f: f, jax.jit], ids=["eager", "jit"])
def test_constant_velocity_has_zero_jerk(variant):
    frames = 4 * W_NEW
    world = _static_bodies([(0, 0), (1, 0), (0, 3), (1, 3)], frames)
    world = world + (np.arange(frames)[None, :, None, None] * np.array([0.01, 0.0, 0.02]))  # constant velocity
    partner = jnp.asarray(np.tile([1, 0, 3, 2], (4, 1)))
    m = variant(lambda p, q, r: EV.episode_metrics(p, q, r, half=3))(_clips(world.astype(np.float32)), partner, jnp.ones(4))
    np.testing.assert_allclose(np.asarray(m.jerk_sum), 0.0, atol=1e-5)
    assert float(m.jerk_count) == 3 * 4  # 3 seams x 4 characters
    assert float(m.regroup_count) == 0.0 and float(m.new_pairs) == 0.0
    row = EV.summarize(jax.tree_util.tree_map(lambda x: x[None], m), data_jerk=0.5)
    assert row["TS"] < 1e-5 and abs(row["AUJ"] - 0.5 * 7) < 1e-4 and row["TS_regroup"] is None


def test_kept_and_regrouping_seams_are_averaged_apart():
    """Clip 0 -> 1 keeps every partner and dancer 0 jumps 10 cm there; clip 1 -> 2 re-pairs everyone
    smoothly: TS_kept is that jump's peak over the four kept seams, TS_regroup 0, TS over all eight."""
    frames = 3 * W_NEW
    world = _static_bodies([(0, 0), (1, 0), (0, 3), (1, 3)], frames)
    world[0, W_NEW:, :, 0] += 0.1
    partner = jnp.asarray(np.array([[1, 0, 3, 2], [1, 0, 3, 2], [2, 3, 0, 1]]))
    m = jax.jit(lambda p, q, r: EV.episode_metrics(p, q, r, half=3))(_clips(world.astype(np.float32)), partner,
                                                                      jnp.ones(4))
    assert float(m.jerk_count) == 8 and float(m.regroup_count) == 4
    row = EV.summarize(jax.tree_util.tree_map(lambda x: x[None], m), data_jerk=0.0)
    np.testing.assert_allclose(row["TS_kept"], 0.2 / 4, atol=1e-5)
    np.testing.assert_allclose(row["TS"], 0.2 / 8, atol=1e-5)
    assert row["TS_regroup"] < 1e-5 and row["regroup_transitions"] == 4


def test_a_seam_jump_is_seen_at_the_seam():
    frames = 3 * W_NEW
    world = _static_bodies([(0, 0), (1, 0)], frames)
    world[:, 2 * W_NEW:, :, 0] += 0.1  # a 10 cm jump into clip 2
    m = EV.episode_metrics(_clips(world), jnp.asarray(np.tile([1, 0], (3, 1))), jnp.ones(2), half=3)
    curve = np.asarray(m.jerk_sum) / float(m.jerk_count)  # two seams, the second jumps
    # Jerk of a step d: entries d, 2d, d around it (third difference), the 2d one centred on the
    # seam; averaged over the two seams (one without a jump).
    np.testing.assert_allclose(curve[2:5], 0.5 * np.array([0.1, 0.2, 0.1]), atol=1e-5)
    assert int(np.argmax(curve)) == 3 and curve[[0, 1, 5, 6]].max() < 1e-5


def test_known_layout_gives_known_hd_and_imaginary_slots_are_excluded():
    frames = 2 * W_NEW
    # Real characters on the corners of a 2 m square; slot 4 is imaginary and far away; slot 5 too.
    world = _static_bodies([(0, 0), (2, 0), (2, 2), (0, 2), (50, 50), (60, 60)], frames)
    partner = jnp.asarray(np.tile([1, 0, 3, 2, -1, -1], (2, 1)))
    real = jnp.asarray([1, 1, 1, 1, 0, 0], jnp.float32)
    m = EV.episode_metrics(_clips(world), partner, real, half=3)
    want = (4 * 2.0 + 2 * 2 * np.sqrt(2)) / 6
    assert abs(float(m.hip_distance) - want) < 1e-4
    assert float(m.close_share) == 0.0
    # Histograms hold only real pairs: 6 pairs x 16 frames, of which 2 partner pairs.
    assert abs(float(m.hist_partner.sum()) - 2 * frames) < 1e-3
    assert abs(float(m.hist_other.sum()) - 4 * frames) < 1e-3


def test_non_partner_close_share():
    frames = 2 * W_NEW
    # 0 and 1 are partners 0.2 m apart (close, but partners); 2 stands 0.1 m from 0 (not a partner).
    world = _static_bodies([(0, 0), (0.2, 0), (0, 0.1), (5, 5)], frames)
    partner = jnp.asarray(np.tile([1, 0, 3, 2], (2, 1)))
    m = EV.episode_metrics(_clips(world), partner, jnp.ones(4), half=3)
    # Non-partner pairs: (0,2) 0.1 m, (1,2) 0.22 m: both close; (0,3), (1,3), (2,3) far -> 2 of 4... (2,3) partners.
    # Non-partners: (0,2), (0,3), (1,2), (1,3) -> close: (0,2), (1,2) -> 2 / 4.
    assert abs(float(m.close_share) - 0.5) < 1e-6


def test_mode_count():
    edges = np.linspace(0, 8, 161)
    centres = 0.5 * (edges[1:] + edges[:-1])
    one = np.exp(-0.5 * ((centres - 2.0) / 0.3) ** 2)
    two = one + 0.6 * np.exp(-0.5 * ((centres - 0.7) / 0.15) ** 2)
    assert EV.count_modes(one * 1000, edges) == 1
    assert EV.count_modes(two * 1000, edges) == 2


# ----------------------------------------------------------------------------- batched == loop

H, NEW = 4, 6
CFG = S.SpaceConfig(observed=H, new=NEW, first_clip_steps=0, guidance=GuidanceConfig(guidance_scale=5.0, acc_weight=0.0), seam_blend=NEW,
                    sampler=SamplerConfig(num_steps=2))
STATS01 = rep.NormStats(np.zeros(rep.FEATURE_DIM, np.float32), np.ones(rep.FEATURE_DIM, np.float32))


def _template_pair(frames=H + NEW, speed=0.01):
    from mcia.data.skeleton import LEFT_HIP, LEFT_SHOULDER, NUM_JOINTS, RIGHT_HIP, RIGHT_SHOULDER

    body = np.zeros((NUM_JOINTS, 3), np.float32)
    body[:, 1] = np.linspace(0.9, 1.6, NUM_JOINTS)
    body[LEFT_HIP, 0], body[RIGHT_HIP, 0] = 0.1, -0.1
    body[LEFT_SHOULDER, 0], body[RIGHT_SHOULDER, 0] = 0.18, -0.18
    t = np.arange(frames + 1, dtype=np.float32)[:, None, None]
    a = body[None] + t * np.array([0.0, 0.0, speed], np.float32)
    b = np.asarray(rep.rotate_y(jnp.asarray(body), jnp.float32(np.pi))) + np.array([0, 0, 0.8], np.float32)
    b = b[None] + t * np.array([speed, 0.0, 0.0], np.float32)
    return np.asarray(rep.window_features(jnp.asarray(np.stack([a, b])), None)[0])


def _noisy_template_apply(params, x, t, c):
    """x0 = a fixed pair plus a little of the input (so seeds differ)."""
    return params + 0.05 * x


def test_batched_evaluation_equals_a_loop_over_seeds():
    net = make_net(_noisy_template_apply, jnp.asarray(_template_pair()), STATS01, 0, 1)
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    evaluate = EV.make_evaluator(6, 3, SC.random_policy, CFG, half=3)
    batched = evaluate(net, keys)
    chex_shape = batched.hip_distance.shape
    assert chex_shape == (3,)
    def one_episode(n, k):
        ep = EV.run_episode(n, k, 6, 3, SC.random_policy, CFG)
        return EV.episode_metrics(ep.positions, ep.partner, ep.real, 3, ep.raw_positions)

    one = jax.jit(one_episode)
    for i, k in enumerate(keys):
        single = one(net, k)
        for name, a, b in zip(EV.EpisodeMetrics._fields, single, batched):
            for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
                np.testing.assert_allclose(np.asarray(x), np.asarray(y)[i], rtol=2e-4, atol=2e-4, err_msg=name)
    # Seeds differ (the batch is not one episode repeated), and imaginary slots are never counted.
    assert np.ptp(np.asarray(batched.hip_distance)) > 0
    assert np.all(np.asarray(batched.jerk_count) == 6 * 2)  # 6 real characters x 2 seams
    row = EV.summarize(batched, data_jerk=0.01)
    json.dumps(row)  # a table row is plain JSON
    assert row["seeds"] == 3 and row["HD"] > 0
    # The seed spread of the partner distance, to compare two models' scenes on the same keys.
    np.testing.assert_allclose(row["partner_hip_distance_std"], np.std(np.asarray(batched.partner_hip_distance)),
                               rtol=1e-6)


def test_episode_needs_a_transition():
    net = make_net(_noisy_template_apply, jnp.asarray(_template_pair()), STATS01, 0, 1)
    with pytest.raises(ValueError, match="at least 2 clips"):
        EV.run_episode(net, jax.random.PRNGKey(0), 4, 1, SC.keep_policy, CFG)


def _seed_metrics(rng, gap: float, jitter: float, partner) -> EV.EpisodeMetrics:
    """Episode metrics of 8 seeds of 4 static characters at (0, 0), (g, 0), (0, 3), (g, 3), with
    g = gap + jitter * uniform per seed and the partner table ``partner [4]``; stacked ``[8]``."""
    out = []
    for _ in range(8):
        g = gap + jitter * rng.random()
        world = _static_bodies([(0, 0), (g, 0), (0, 3), (g, 3)], 4 * W_NEW)
        out.append(EV.episode_metrics(_clips(world), jnp.asarray(np.tile(partner, (4, 1))), jnp.ones(4), half=3))
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *out)


def test_entry_point_configs_refuse_bad_values_and_claims_read_the_rows():
    from experiments import applications, evaluate

    with pytest.raises(ValueError, match="unknown"):
        evaluate.EvaluateConfig(methods=("bogus",))
    with pytest.raises(ValueError, match="--seeds"):
        evaluate.EvaluateConfig(seeds=0)
    with pytest.raises(ValueError, match="unknown"):
        applications.ApplicationsConfig(rows=("large_scene_7",))
    # Claims read the per-seed metrics of two methods on the same seeds (paired intervals).
    rng = np.random.default_rng(0)
    results = {("Ours", 4): (_seed_metrics(rng, 1.0, 0.1, [1, 0, 3, 2]), None),  # offset moves the hips apart
               ("InterGen", 4): (_seed_metrics(rng, 0.2, 0.1, [1, 0, 3, 2]), None)}
    entries = evaluate.claim_entries(results, 4, {})
    hd = next(e for e in entries if e["claim"].startswith("HD"))
    assert hd["holds"] and hd["ci95"][0] > 0.1 and hd["seeds"] == 8 and hd["characters"] == 4
    assert all(e["claim"].split("(")[1].startswith("Ours") for e in entries)
    assert not any(e["claim"].startswith("TS(") for e in entries)  # InterGen† did not run


def test_versus_paper_entries_give_better_worse_or_no_difference():
    """The comparison with the paper's configuration: paired, lower is better, three verdicts."""
    from experiments import evaluate

    rng = np.random.default_rng(1)
    # 0 and 1 are NOT partners (0-2, 1-3): a gap < 0.3 m makes them close.
    far, near = _seed_metrics(rng, 1.0, 0.02, [2, 3, 0, 1]), _seed_metrics(rng, 0.1, 0.02, [2, 3, 0, 1])
    entries = {e["statistic"]: e for e in evaluate.versus_paper_entries("InterGen†", 4, far, near, {})}
    assert set(entries) == set(evaluate.VERSUS_PAPER_STATS) - {"FID_k", "FID_g", "FID_i"}  # no FID reference
    assert entries["non_partner_close_share"]["verdict"] == "better"
    assert entries["foot_skating"]["verdict"] == "no difference shown"  # both stand still
    back = {e["statistic"]: e for e in evaluate.versus_paper_entries("InterGen†", 4, near, far, {})}
    assert back["non_partner_close_share"]["verdict"] == "worse" and back["non_partner_close_share"]["seeds"] == 8


def test_raw_ts_of_a_clip_with_a_known_jump_equals_the_hand_value():
    frames = 3 * W_NEW
    world = _static_bodies([(0, 0), (1, 0)], frames)
    raw = world.copy()
    raw[:, 2 * W_NEW:, :, 0] += 0.1  # the model's clip 2 starts 10 cm off; blending hid it in the output
    partner = jnp.asarray(np.tile([1, 0], (3, 1)))
    m = jax.jit(lambda p, q, r, w: EV.episode_metrics(p, q, r, 3, w))(_clips(world), partner, jnp.ones(2), _clips(raw))
    row = EV.summarize(jax.tree_util.tree_map(lambda x: x[None], m), data_jerk=0.0)
    # Jerk of a step d: d, 2d, d around the seam, the 2d entry centred; two seams, one jumps.
    assert row["TS"] < 1e-5
    np.testing.assert_allclose(row["TS_raw"], 0.5 * 0.2, atol=1e-5)
    np.testing.assert_allclose(row["AUJ_raw"], 0.5 * (0.1 + 0.2 + 0.1), atol=1e-4)
    np.testing.assert_allclose(row["seam_jump_m"], 0.5 * 0.1, atol=1e-5)  # pelvis step, mean over transitions
    np.testing.assert_allclose(row["blend_offset_m"], 0.5 * 0.1, atol=1e-5)
    assert row["partner_tenure_clips"] == 3.0 and row["distinct_partners_mean"] == 1.0
    assert row["partnered_share"] == 1.0
    np.testing.assert_allclose(row["partner_hip_distance_m"], 1.0, atol=1e-5)


def test_partnered_share_counts_real_partners_only():
    """Clips danced beside a virtual partner (or a filler) are not partnered: 4 of 9 real samples."""
    partner = jnp.asarray([[1, 0, 3, 2], [2, -1, 0, -1], [-1, -1, -1, -1]])
    real = jnp.broadcast_to(jnp.asarray([1.0, 1.0, 1.0, 0.0]), (3, 4))
    share = jax.jit(EV.partnered_share)(partner, real)
    np.testing.assert_allclose(share, 4 / 9, rtol=1e-6)


def test_space_for_keeps_a_caller_s_no_guidance():
    """Independent pairs never guide; the others guide unless the caller turned guidance off
    (``--no-guidance`` was once overridden by the method, silently measuring the guided space)."""
    from mcia.evaluation.methods import space_for

    guided, unguided = S.SpaceConfig(), S.SpaceConfig(guidance=GuidanceConfig(enabled=False))
    assert space_for("InterGen†", guided).guidance.enabled and space_for("Ours", guided).guidance.enabled
    assert not space_for("InterGen", guided).guidance.enabled
    assert not space_for("independent_pairs_grid", guided).guidance.enabled
    for method in ("InterGen†", "Ours", "keep_partners", "InterGen"):
        assert not space_for(method, unguided).guidance.enabled, method
    assert space_for("InterGen†", guided).sampler == guided.sampler  # nothing else is touched


def test_random_matchings_control_draws_only_matchings_in_the_guided_space():
    """The partnered chance baseline: uniform over the three perfect matchings (every dancer with a
    real partner), in the space with guidance, as InterGen† but for the action set."""
    from mcia.evaluation.methods import METHODS, policy_for, space_for
    from mcia.interaction import groups as G

    assert "random_matchings" in METHODS
    assert space_for("random_matchings", S.SpaceConfig()).guidance.enabled
    scene, _ = SC.empty_scene(16, S.SpaceConfig())
    draw = jax.jit(jax.vmap(policy_for("random_matchings", "learned"), in_axes=(0, None)))
    actions = np.asarray(draw(jax.random.split(jax.random.PRNGKey(0), 256), scene))  # [256, U]
    np.testing.assert_array_equal(np.unique(actions), np.arange(G.NUM_MATCHINGS))
    everything = np.asarray(jax.jit(jax.vmap(policy_for("InterGen†", "learned"), in_axes=(0, None)))(
        jax.random.split(jax.random.PRNGKey(0), 256), scene))
    assert everything.max() >= G.NUM_MATCHINGS  # InterGen† draws from all ten
