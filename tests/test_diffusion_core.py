"""Schedule, cooperative denoiser and DDIM sampler (docs/METHOD.md §3), on tiny models and few frames."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcia.diffusion import (
    DenoiserConfig,
    InteractionDenoiser,
    SamplerConfig,
    count_params,
    cosine_schedule,
    ddim_step,
    dpmpp_2m_step,
    ddim_timesteps,
    flops_per_forward,
    init_params,
    make_denoise_fn,
    make_sampler,
    q_sample,
    sample,
)

# Every function that runs inside jit later is tested with and without it.
variants = pytest.mark.parametrize("variant", [lambda f: f, jax.jit], ids=["eager", "jit"])

TINY = DenoiserConfig(width=32, blocks=1, heads=2, ffn=64, max_frames=16)
FRAMES = 12
D = 262


@pytest.fixture(scope="module")
def schedule():
    return cosine_schedule()


@jax.jit
def _perturb(params, key, scale=0.1):
    """Random non-zero parameters (the zero-initialised ones included), as after training."""
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(
        tree, [leaf + scale * jax.random.normal(k, leaf.shape) for leaf, k in zip(leaves, keys)]
    )


@pytest.fixture(scope="module")
def trained_like():
    """(model, params) of a tiny denoiser with random (non-zero-init) parameters."""
    params = _perturb(init_params(TINY, jax.random.PRNGKey(0), FRAMES), jax.random.PRNGKey(1))
    return InteractionDenoiser(TINY), params


# ----------------------------------------------------------------------------------- schedule


def test_cosine_schedule_sanity(schedule):
    acp = np.asarray(schedule.alphas_cumprod)
    betas = np.asarray(schedule.betas)
    assert schedule.num_steps == 1000 and acp.shape == (1000,)
    assert np.all(np.diff(acp) < 0), "alphas_cumprod must decrease"
    assert np.all((acp > 0) & (acp <= 1))
    assert np.all((betas > 0) & (betas <= 0.999 + 1e-7)) and betas[-1] == pytest.approx(0.999)
    np.testing.assert_allclose(acp, np.cumprod(1.0 - betas), rtol=1e-4)
    np.testing.assert_allclose(schedule.alphas_cumprod_prev[1:], acp[:-1])
    np.testing.assert_allclose(schedule.sqrt_alphas_cumprod**2 + schedule.sqrt_one_minus_alphas_cumprod**2, 1.0, rtol=1e-5)
    assert acp[0] > 0.9999 and acp[-1] < 1e-6  # nearly clean at t = 0, nearly pure noise at the end
    with pytest.raises(ValueError, match="max_beta"):
        cosine_schedule(max_beta=1.5)


@variants
def test_q_sample(schedule, variant):
    x0 = jax.random.normal(jax.random.PRNGKey(0), (3, 2, FRAMES, D))
    noise = jax.random.normal(jax.random.PRNGKey(1), x0.shape)
    x_t = variant(q_sample)(schedule, x0, jnp.array([0, 500, 999]), noise)
    chex.assert_shape(x_t, x0.shape)
    np.testing.assert_allclose(x_t[0], x0[0], atol=0.05)  # t = 0: almost clean
    np.testing.assert_allclose(x_t[2], noise[2], atol=1e-3)  # t = 999: almost pure noise
    a, b = schedule.sqrt_alphas_cumprod[500], schedule.sqrt_one_minus_alphas_cumprod[500]
    np.testing.assert_allclose(x_t[1], a * x0[1] + b * noise[1], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="t must be"):
        q_sample(schedule, x0, jnp.array([0, 1]), noise)


def test_ddim_timesteps():
    ts = ddim_timesteps(1000, 20)
    assert ts.shape == (20,) and ts[0] == 999 and ts[-1] == 0
    assert np.all(np.diff(ts) < 0)
    gaps = -np.diff(ts)
    assert gaps.max() - gaps.min() <= 1  # evenly spaced
    np.testing.assert_array_equal(ddim_timesteps(10, 10), np.arange(9, -1, -1))
    assert ddim_timesteps(1000, 1).tolist() == [999]
    with pytest.raises(ValueError, match="num_sample_steps"):
        ddim_timesteps(10, 11)


def test_ddim_timesteps_trailing():
    """Trailing spacing: evenly spaced from T − 1 down, the last step at T/S − 1, not at t = 0."""
    assert ddim_timesteps(1000, 4, "trailing").tolist() == [999, 749, 499, 249]
    ts = ddim_timesteps(1000, 20, "trailing")
    assert ts.dtype == np.int32 and ts[0] == 999 and ts[-1] == 49 and np.all(-np.diff(ts) == 50)
    np.testing.assert_array_equal(ddim_timesteps(10, 10, "trailing"), ddim_timesteps(10, 10))  # every step: the same
    assert ddim_timesteps(1000, 1, "trailing").tolist() == [999]
    with pytest.raises(ValueError, match="spacing must be one of"):
        ddim_timesteps(1000, 4, "leading")
    with pytest.raises(ValueError, match="SamplerConfig.timestep_spacing"):
        SamplerConfig(timestep_spacing="even")


@variants
def test_ddim_with_exact_x0_follows_the_forward_process(schedule, variant):
    """Given the true x0, deterministic DDIM keeps ε fixed: x_{t'} = √ᾱ_{t'} x0 + √(1−ᾱ_{t'}) ε,
    and the last step (t_prev = −1) returns x0 exactly."""
    x0 = jax.random.normal(jax.random.PRNGKey(0), (2, FRAMES, D))
    eps = jax.random.normal(jax.random.PRNGKey(1), x0.shape)
    deterministic = variant(lambda x, x0, t, t_prev: ddim_step(schedule, x, x0, t, t_prev))
    stochastic = variant(lambda x, x0, t, t_prev, z: ddim_step(schedule, x, x0, t, t_prev, 1.0, z))
    ts = ddim_timesteps(1000, 8)
    x = q_sample(schedule, x0, ts[0], eps)
    for t, t_prev in zip(ts, list(ts[1:]) + [-1]):
        x = deterministic(x, x0, t, t_prev)
        if t_prev >= 0:
            np.testing.assert_allclose(x, q_sample(schedule, x0, t_prev, eps), atol=2e-4)
    np.testing.assert_array_equal(x, x0)
    # Stochastic DDIM still lands exactly on x0; its noise must be given.
    z = jax.random.normal(jax.random.PRNGKey(2), x0.shape)
    np.testing.assert_array_equal(stochastic(x, x0, 0, -1, z), x0)
    x_mid = stochastic(q_sample(schedule, x0, 500, eps), x0, 500, 250, z)
    assert not np.allclose(x_mid, q_sample(schedule, x0, 250, eps), atol=1e-3)
    with pytest.raises(ValueError, match="noise"):
        ddim_step(schedule, x, x0, 500, 250, eta=1.0)


# ----------------------------------------------------------------------------------- denoiser


def _inputs(batch=3, frames=FRAMES, seed=0):
    x = jax.random.normal(jax.random.PRNGKey(seed), (batch, 2, frames, D))
    t = jnp.array([999, 400, 3][:batch] + [0] * max(0, batch - 3), jnp.int32)
    c = jnp.arange(batch, dtype=jnp.int32) % (TINY.num_motion_types + 1)
    return x, t, c


@variants
def test_denoiser_shape_and_zero_output_at_init(variant):
    model = InteractionDenoiser(TINY)
    params = init_params(TINY, jax.random.PRNGKey(0), FRAMES)
    x, t, c = _inputs()
    out = variant(lambda p, x, t, c: model.apply(p, x, t, c, deterministic=True))(params, x, t, c)
    chex.assert_shape(out, (3, 2, FRAMES, D))
    np.testing.assert_array_equal(out, 0.0)  # zero-initialised output projection
    assert params["params"]["motion_type"]["embedding"].shape == (TINY.num_motion_types + 1, TINY.width)
    with pytest.raises(ValueError, match="262"):
        model.apply(params, jnp.zeros((1, 2, FRAMES, 10)), t[:1], c[:1])
    with pytest.raises(ValueError, match="max_frames"):
        model.apply(params, jnp.zeros((1, 2, 17, D)), t[:1], c[:1])


@variants
def test_denoiser_is_person_symmetric(trained_like, variant):
    model, params = trained_like
    x, t, c = _inputs()
    apply = variant(lambda p, x, t, c: model.apply(p, x, t, c, deterministic=True))
    out = apply(params, x, t, c)
    swapped = apply(params, x[:, ::-1], t, c)
    assert float(jnp.abs(out).mean()) > 1e-2  # not trivially zero
    np.testing.assert_allclose(swapped, out[:, ::-1], atol=1e-5)
    if variant is not jax.jit:
        return  # the rest is about the model, not the transformation: check it once, under jit
    # ...and the persons do interact: changing person 1 changes person 0's prediction.
    poked = apply(params, x.at[:, 1].add(1.0), t, c)
    assert not np.allclose(poked[:, 0], out[:, 0], atol=1e-4)
    # Condition and timestep matter; the learned positional table is symmetric too.
    assert not np.allclose(apply(params, x, t, (c + 1) % 3), out, atol=1e-4)
    assert not np.allclose(apply(params, x, t[::-1], c), out, atol=1e-4)
    learned = dataclasses.replace(TINY, positional="learned")
    p_l = _perturb(init_params(learned, jax.random.PRNGKey(3), FRAMES), jax.random.PRNGKey(4))
    apply_l = jax.jit(lambda x: InteractionDenoiser(learned).apply(p_l, x, t, c))
    np.testing.assert_allclose(apply_l(x[:, ::-1]), apply_l(x)[:, ::-1], atol=1e-5)


def test_denoiser_dropout_uses_its_rng(trained_like):
    model, params = trained_like
    x, t, c = _inputs()
    train = lambda k: model.apply(params, x, t, c, deterministic=False, rngs={"dropout": k})  # noqa: E731
    np.testing.assert_array_equal(train(jax.random.PRNGKey(0)), train(jax.random.PRNGKey(0)))
    assert not np.allclose(train(jax.random.PRNGKey(0)), train(jax.random.PRNGKey(1)))
    assert not np.allclose(train(jax.random.PRNGKey(0)), model.apply(params, x, t, c, deterministic=True))


def test_param_count_and_flops():
    params = init_params(TINY, jax.random.PRNGKey(0), FRAMES)
    w, f, ffn = TINY.width, TINY.ffn, TINY.feature_dim
    dense = lambda i, o: i * o + o  # noqa: E731
    block = 4 * dense(w, 2 * w) + dense(w, 3 * w) + 3 * dense(w, w) + dense(w, 2 * w) + dense(w, ffn) + dense(ffn, w)
    expected = (
        dense(w, w) + dense(w, w) + 3 * w  # timestep MLP, motion-type table
        + dense(f, w) + TINY.blocks * block + dense(w, 2 * w) + dense(w, f)
    )
    assert count_params(params) == expected
    # The analytic matmul count agrees with XLA's own count (which adds the elementwise work).
    model = InteractionDenoiser(TINY)
    x, t, c = _inputs(batch=1)
    analysis = jax.jit(lambda p: model.apply(p, x, t, c)).lower(params).compile().cost_analysis()
    analysis = analysis[0] if isinstance(analysis, (list, tuple)) else analysis
    ratio = flops_per_forward(TINY, FRAMES) / analysis["flops"]
    assert 0.85 < ratio <= 1.0, ratio
    big = DenoiserConfig.intergen_preset()
    assert (big.width, big.blocks, big.heads, big.ffn) == (1024, 8, 8, 2048)
    assert flops_per_forward(big, 40) > 20 * flops_per_forward(DenoiserConfig(), 40)
    with pytest.raises(ValueError, match="divisible"):
        DenoiserConfig(width=30, heads=4)


# ----------------------------------------------------------------------------------- sampler


def _window(seed=0, observed_frames=4):
    observed = jax.random.normal(jax.random.PRNGKey(100 + seed), (2, FRAMES, D))
    mask = jnp.zeros((2, FRAMES, 1)).at[:, :observed_frames].set(1.0)
    return observed, mask


FAST = SamplerConfig(num_steps=6, decode="positions")  # these tests check the sampler, no representation


@pytest.fixture(scope="module")
def fast_sampler(trained_like):
    """One jitted sampler shared by the tests (compiled once per mask shape)."""
    model, params = trained_like
    return make_sampler(model, params, FAST)


def test_sampler_inpaints_observed_frames_exactly(trained_like, fast_sampler):
    model, params = trained_like
    observed, mask = _window()
    # Garbage (NaN) where unobserved must not leak; person 1 is a virtual partner (nothing observed).
    mask = mask.at[1].set(0.0)
    garbage = jnp.where(mask > 0, observed, jnp.nan)
    x0 = fast_sampler(jax.random.PRNGKey(0), garbage, mask, 0)
    chex.assert_shape(x0, (2, FRAMES, D))
    chex.assert_tree_all_finite(x0)
    np.testing.assert_array_equal(x0[0, :4], observed[0, :4])
    assert not np.allclose(x0[0, 4:], observed[0, 4:], atol=0.1)
    # A full-shape mask works the same as the broadcast one.
    full = jnp.broadcast_to(mask, observed.shape)
    x0_full = fast_sampler(jax.random.PRNGKey(0), garbage, full, 0)
    np.testing.assert_allclose(x0_full, x0, atol=1e-5)
    with pytest.raises(ValueError, match="mask"):
        sample(make_denoise_fn(model, params), jax.random.PRNGKey(0), observed, jnp.ones((3, FRAMES, 1)), FAST, 0)
    with pytest.raises(ValueError, match="observed"):
        sample(make_denoise_fn(model, params), jax.random.PRNGKey(0), observed[0], mask[0], FAST, 0)


def test_sampler_deterministic_per_key_and_vmap_equals_loop(trained_like, fast_sampler):
    model, params = trained_like
    sampler = fast_sampler
    observed, mask = _window()
    a = sampler(jax.random.PRNGKey(0), observed, mask, 1)
    np.testing.assert_array_equal(a, sampler(jax.random.PRNGKey(0), observed, mask, 1))
    assert not np.allclose(a[:, 4:], sampler(jax.random.PRNGKey(1), observed, mask, 1)[:, 4:], atol=1e-3)

    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    obs = jnp.stack([_window(s)[0] for s in range(3)])
    masks = jnp.stack([mask, mask, jnp.zeros_like(mask)])  # the last group: nothing observed
    types = jnp.array([0, 1, 0])
    denoise = make_denoise_fn(model, params)
    batched = jax.jit(jax.vmap(lambda k, o, m, c: sample(denoise, k, o, m, FAST, c)))(keys, obs, masks, types)
    looped = jnp.stack([sampler(keys[i], obs[i], masks[i], types[i]) for i in range(3)])
    np.testing.assert_allclose(batched, looped, atol=1e-4)


def test_sampler_stochastic_eta(trained_like, fast_sampler):
    model, params = trained_like
    observed, mask = _window()
    noisy = dataclasses.replace(FAST, eta=1.0, solver="ddim")
    a = make_sampler(model, params, noisy)(jax.random.PRNGKey(0), observed, mask, 0)
    b = fast_sampler(jax.random.PRNGKey(0), observed, mask, 0)
    chex.assert_tree_all_finite(a)
    np.testing.assert_array_equal(a[:, :4], observed[:, :4])
    assert not np.allclose(a, b, atol=1e-3)


def test_guidance_pulls_toward_target(trained_like):
    """J = −‖x0 − target‖²: guided samples end nearer the target than unguided ones, more so
    with a larger scale; the observed frames stay exactly as given."""
    model, params = trained_like
    observed, mask = _window()
    target = jnp.full(observed.shape, 2.0)
    pull = lambda x0: -jnp.sum((x0 - target) ** 2)  # noqa: E731
    draw = jax.jit(
        lambda s: sample(make_denoise_fn(model, params), jax.random.PRNGKey(0), observed, mask,
                         SamplerConfig(num_steps=6, decode="positions"), 0, guidance_fn=pull, guidance_scale=s)
    )  # the scale is traced, so all three draws share one compilation
    dist = lambda x: float(jnp.linalg.norm((x - target)[:, 4:]))  # noqa: E731
    free, mild, strong = (draw(jnp.float32(s)) for s in (0.0, 0.1, 0.25))
    assert dist(strong) < dist(mild) < 0.9 * dist(free)
    assert dist(strong) < 0.6 * dist(free)
    np.testing.assert_array_equal(strong[:, :4], observed[:, :4])


def test_classifier_free_guidance_combines_conditional_and_null():
    """A denoiser that predicts a constant per motion type: x0 = u + s (c − u) exactly."""
    levels = jnp.array([1.0, -2.0, 0.5])  # types 0, 1 and the null type 2
    calls = []

    def denoise(x, t, c):
        calls.append(x.shape[0])
        return jnp.broadcast_to(levels[c][:, None, None, None], x.shape)

    observed, mask = _window()
    config = SamplerConfig(num_steps=4, cfg_scale=3.0, decode="positions")
    x0 = jax.jit(lambda k: sample(denoise, k, observed, 0.0 * mask, config, 1, null_motion_type=2))(
        jax.random.PRNGKey(0)
    )
    np.testing.assert_allclose(x0, 0.5 + 3.0 * (-2.0 - 0.5), rtol=1e-5)
    assert calls == [2]  # one traced, batched call of the network per step (inside the scan)
    with pytest.raises(ValueError, match="null_motion_type"):
        sample(denoise, jax.random.PRNGKey(0), observed, mask, config, 1)


def test_prefix_guidance_combines_the_clean_and_the_noisy_prefix():
    """A linear denoiser (half its input, half the mean of the first h frames): the chain is then
    affine in each step's x0, so with the first step guided on the prefix the sample is affine
    in the scale (x(w) = x(0) + w (x(1) − x(0))), w = 1 is the plain chain, w = 0 the chain that
    does not see the prefix clean at that step, prefix_cfg_steps picks the guided steps, and an
    unconditional window (mask 0) does not change."""
    h = 4
    observed, mask = _window(observed_frames=h)
    observed = observed + 2.0  # a prefix unlike the noise, so that seeing it clean matters

    def denoise(x, t, c):
        return 0.5 * x + 0.5 * jnp.mean(x[:, :, :h], axis=(2, 3), keepdims=True)

    def draw(scale, steps=1, m=mask, solver="ddim"):
        config = SamplerConfig(num_steps=4, decode="positions", solver=solver, prefix_cfg_scale=scale,
                               prefix_cfg_steps=steps)
        return np.asarray(jax.jit(lambda k: sample(denoise, k, observed, m, config, 0))(jax.random.PRNGKey(3)))

    for solver in ("ddim", "dpmpp_2m"):
        x0, x1, x3 = (draw(w, solver=solver) for w in (0.0, 1.0, 3.0))
        np.testing.assert_allclose(x1, draw(1.0, steps=0, solver=solver), rtol=1e-6)
        np.testing.assert_allclose(x3, x0 + 3.0 * (x1 - x0), rtol=1e-4, atol=1e-5)
        assert np.abs(x3 - x1)[:, h:].mean() > 1e-2, "the scale changed nothing: the test would be vacuous"
        np.testing.assert_array_equal(x3[:, :h], np.asarray(observed[:, :h]))  # observed frames kept exactly
    assert np.abs(draw(3.0, steps=2) - draw(3.0)).mean() > 1e-2  # the second step guided too
    # No prefix: both branches see the same input.
    np.testing.assert_allclose(draw(3.0, m=0.0 * mask), draw(1.0, m=0.0 * mask), rtol=1e-6)
    with pytest.raises(ValueError, match="prefix_cfg_steps"):
        SamplerConfig(num_steps=4, prefix_cfg_steps=5)
    with pytest.raises(ValueError, match="clean_observed"):
        SamplerConfig(prefix_cfg_scale=2.0, clean_observed=False)


@pytest.mark.parametrize("solver", ["ddim", "dpmpp_2m"])
@pytest.mark.parametrize("spacing", ["linspace", "trailing"])
def test_sampler_matches_ddim_on_gaussian_data(schedule, spacing, solver):
    """With the exact posterior-mean denoiser for data ~ N(μ, σ²), each DDIM (or DPM-Solver++(2M))
    step is affine, so a sample is ``gain · z + offset`` for the initial noise z; the sampler must
    reproduce the gain and offset of an independent float64 recursion written from the papers'
    formulas (checks noise, timesteps, coefficients and, for 2M, the previous step's x0 it keeps).
    More steps bring the gain to σ (the discretisation shrinks it with few steps)."""
    mu, sigma = 0.7, 0.3
    acp = schedule.alphas_cumprod

    def denoise(x, t, c):
        a = acp[t][:, None, None, None]
        gain = jnp.sqrt(a) * sigma**2 / (a * sigma**2 + 1.0 - a)
        return mu + gain * (x - jnp.sqrt(a) * mu)

    def affine_map(num_steps):
        acp64 = np.asarray(acp, np.float64)
        ts = ddim_timesteps(1000, num_steps, spacing)
        gain, offset = 1.0, 0.0
        lam = lambda q: 0.5 * np.log(q / (1.0 - q))  # noqa: E731  log(α/σ)
        x0_last, t_last = None, None
        for t, t_prev in zip(ts, list(ts[1:]) + [-1]):
            a, a_prev = acp64[t], (1.0 if t_prev < 0 else acp64[t_prev])
            k = np.sqrt(a) * sigma**2 / (a * sigma**2 + 1.0 - a)
            x0 = np.array([k * gain, mu - k * np.sqrt(a) * mu + k * offset])
            if solver == "ddim" or t_prev < 0:
                eps = (np.array([gain, offset]) - np.sqrt(a) * x0) / np.sqrt(1 - a)
                gain, offset = np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * eps
            else:  # Lu et al. 2022, DPM-Solver++(2M): first order at the first step
                h = lam(a_prev) - lam(a)
                d = x0 if x0_last is None else x0 + (x0 - x0_last) * h / (2.0 * (lam(a) - lam(acp64[t_last])))
                gain, offset = (np.sqrt((1 - a_prev) / (1 - a)) * np.array([gain, offset])
                                + np.sqrt(a_prev) * (1.0 - np.exp(-h)) * d)
            x0_last, t_last = x0, t
        return gain, offset

    observed = jnp.zeros((2, 4, D))
    key = jax.random.PRNGKey(0)
    z = jax.random.normal(jax.random.split(key)[0], observed.shape)  # the sampler's initial noise
    for steps in (20, 4):
        config = SamplerConfig(num_steps=steps, timestep_spacing=spacing, solver=solver, decode="positions")
        draw = jax.jit(lambda k: sample(denoise, k, observed, 0.0, config, 0))(key)
        gain, offset = affine_map(steps)
        np.testing.assert_allclose(draw, gain * z + offset, atol=2e-4)
    assert abs(affine_map(1000)[0] - sigma) < 1e-3 and abs(affine_map(1000)[1] - mu) < 1e-3


def test_dpmpp_2m_step_is_ddim_without_history_and_second_order_with_it(schedule):
    """The first step (no previous x0) and the last (to the clean sample) are DDIM's update
    exactly; in between, the update's error against the exact solution of the probability-flow
    ODE falls with the step size's square (DDIM's: linearly). Data ~ N(μ, σ²) with the exact
    denoiser, so the ODE is solved in closed form: x_t ↦ μ_t + √(ᾱ_t σ² + 1 − ᾱ_t) · z."""
    key = jax.random.PRNGKey(3)
    x_t, x0, x0_last = jax.random.normal(key, (3, 2, 4, 5))
    np.testing.assert_allclose(dpmpp_2m_step(schedule, x_t, x0, x0_last, 600, 300, -1),
                               ddim_step(schedule, x_t, x0, 600, 300), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(dpmpp_2m_step(schedule, x_t, x0, x0_last, 100, -1, 300), x0)
    with pytest.raises(ValueError, match="eta 0"):
        SamplerConfig(solver="dpmpp_2m", eta=0.5)
    with pytest.raises(ValueError, match="solver"):
        SamplerConfig(solver="euler")

    mu, sigma = 0.7, 0.3
    acp = np.asarray(schedule.alphas_cumprod, np.float64)
    std = lambda t: np.sqrt(acp[t] * sigma**2 + 1.0 - acp[t])  # noqa: E731  marginal std at t
    denoise = lambda x, t: mu + np.sqrt(acp[t]) * sigma**2 / std(t) ** 2 * (x - np.sqrt(acp[t]) * mu)  # noqa: E731
    exact = lambda z, t: np.sqrt(acp[t]) * mu + std(t) * z  # noqa: E731  the ODE's path through z

    def error(solver, stride):
        """|x_{t−s} − exact| after one step from t = 500 (x at 500 + s given exactly)."""
        t_last, t, t_prev = 500 + stride, 500, 500 - stride
        z = np.float64(1.3)
        x = exact(z, t)
        args = (jnp.float32(x), jnp.float32(denoise(x, t)))
        if solver == "ddim":
            out = ddim_step(schedule, *args, t, t_prev)
        else:
            out = dpmpp_2m_step(schedule, *args, jnp.float32(denoise(exact(z, t_last), t_last)), t, t_prev, t_last)
        return abs(float(out) - exact(z, t_prev))

    ddim_ratio = error("ddim", 100) / error("ddim", 50)
    second_ratio = error("dpmpp_2m", 100) / error("dpmpp_2m", 50)
    assert 3.0 < ddim_ratio < 5.0 and 6.0 < second_ratio < 10.0, (ddim_ratio, second_ratio)


def test_auto_solver_resolves_to_a_models_recommendation_else_2m(trained_like):
    """"auto" (the default) is DPM-Solver++(2M) unless a model recommends another (its file's
    meta "sampler"), or eta > 0 asks for DDIM; an explicit solver is never overridden."""
    from mcia.diffusion import pretrained

    assert SamplerConfig().solver == "auto"
    assert SamplerConfig().resolved().solver == "dpmpp_2m"
    assert SamplerConfig(eta=0.5).resolved().solver == "ddim"
    assert SamplerConfig().resolved("ddim").solver == "ddim"
    assert SamplerConfig(solver="dpmpp_2m").resolved("ddim").solver == "dpmpp_2m"
    with pytest.raises(ValueError, match="recommended solver must be one of"):
        SamplerConfig().resolved("euler")
    with pytest.raises(ValueError, match="eta 0"):
        SamplerConfig(eta=0.5).resolved("dpmpp_2m")
    # Sampling with "auto" is sampling with 2M, bit for bit.
    model, params = trained_like
    observed, mask = _window()
    auto = make_sampler(model, params, dataclasses.replace(FAST, solver="auto"))(jax.random.PRNGKey(0), observed, mask, 0)
    two_m = make_sampler(model, params, dataclasses.replace(FAST, solver="dpmpp_2m"))(jax.random.PRNGKey(0), observed,
                                                                                   mask, 0)
    ddim = make_sampler(model, params, dataclasses.replace(FAST, solver="ddim"))(jax.random.PRNGKey(0), observed, mask, 0)
    np.testing.assert_array_equal(auto, two_m)
    assert not np.allclose(auto, ddim, atol=1e-4)
    # The shipped models: the fighting model's file recommends DDIM, the salsa model's nothing.
    fighting = pretrained.load_model(pretrained.DEFAULT_MODEL_PATH.parents[1] / "fighting" / "model.msgpack")
    assert pretrained.resolve_sampler(fighting, SamplerConfig()).solver == "ddim"
    assert pretrained.resolve_sampler(pretrained.load_default(), SamplerConfig()).solver == "dpmpp_2m"
    from mcia.interaction.space import SpaceConfig, for_model

    space = for_model(fighting, SpaceConfig())
    assert space.sampler.solver == "ddim" and space.first_clip_sampler.solver == "ddim"
    assert "5 DDIM steps" in space.steps_label

