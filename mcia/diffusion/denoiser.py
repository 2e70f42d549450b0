"""InterGen-style cooperative two-person denoiser ``g(x_t, t, motion_type) -> x0`` (docs/METHOD.md §3).

Both persons go through the same blocks (shared weights). Persons stay a tensor axis of
size 2 throughout, ``[B, 2, frames, width]``, so every Dense and the self-attention run once
for both persons, and the cross-attention reads the other person by reversing that axis.
Nothing in the network tells person 0 from person 1, so swapping the persons at the input
swaps the outputs (person symmetry).

Block (per person p, other person q, previous states h):
    h1  = h_p + SelfAttn(AdaLN(h_p))                    # own frames
    h2  = h1 + CrossAttn(q = AdaLN(h1), kv = AdaLN(h_q)) # the other person's previous state
    out = h2 + FFN(AdaLN(h2))
AdaLN(h) = LayerNorm(h) · (1 + scale(c)) + shift(c), LayerNorm without affine parameters,
(scale, shift) from a zero-initialised SiLU → Dense of the conditioning vector c.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import partial

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mcia.representation import FEATURE_DIM


@dataclass(frozen=True)
class DenoiserConfig:
    """Size of the denoiser. The default is sized for two CPU cores; see :meth:`intergen_preset`."""

    feature_dim: int = FEATURE_DIM
    width: int = 256  # hidden size of every block
    blocks: int = 4  # cooperative transformer blocks
    heads: int = 4  # attention heads
    ffn: int = 512  # hidden size of the feed-forward layers
    dropout: float = 0.1  # dropout rate in training
    max_frames: int = 64  # longest window the positional embedding supports
    num_motion_types: int = 2  # e.g. salsa, boxing; index num_motion_types is the null type (CFG)
    time_embed_dim: int | None = None  # hidden size of the timestep MLP; None = width
    positional: str = "sinusoidal"  # "sinusoidal" or "learned" (a [max_frames, width] table)

    def __post_init__(self):
        if self.width % self.heads:
            raise ValueError(f"DenoiserConfig: width {self.width} is not divisible by heads {self.heads}")
        if self.width % 2:
            raise ValueError(f"DenoiserConfig: width must be even for sinusoidal embeddings, got {self.width}")
        if self.positional not in ("sinusoidal", "learned"):
            raise ValueError(f"DenoiserConfig: positional must be 'sinusoidal' or 'learned', got {self.positional!r}")
        for name in ("feature_dim", "width", "blocks", "heads", "ffn", "max_frames", "num_motion_types"):
            if getattr(self, name) < 1:
                raise ValueError(f"DenoiserConfig: {name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"DenoiserConfig: dropout must lie in [0, 1), got {self.dropout}")

    @property
    def null_motion_type(self) -> int:
        """Motion-type index meaning "no condition" (classifier-free guidance)."""
        return self.num_motion_types

    @property
    def time_hidden(self) -> int:
        return self.width if self.time_embed_dim is None else self.time_embed_dim

    @classmethod
    def cpu_default(cls, **overrides) -> "DenoiserConfig":
        """The laptop/CPU size (width 256, 4 blocks, 4 heads, FFN 512)."""
        return cls(**overrides)

    @classmethod
    def intergen_preset(cls, **overrides) -> "DenoiserConfig":
        """InterGen's own size: width 1024, 8 blocks, 8 heads, FFN 2048."""
        return dataclasses.replace(cls(width=1024, blocks=8, heads=8, ffn=2048), **overrides)


def sinusoidal_embedding(positions: jnp.ndarray, dim: int, max_period: float = 10000.0) -> jnp.ndarray:
    """Transformer sinusoids: ``[...]`` positions (int or float) → ``[..., dim]`` (sin half, cos half)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    angles = jnp.asarray(positions, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


class AdaLayerNorm(nn.Module):
    """Affine-free LayerNorm modulated by the conditioning vector; identity modulation at init."""

    @nn.compact
    def __call__(self, h: jnp.ndarray, cond: jnp.ndarray) -> jnp.ndarray:
        """h: ``[B, 2, frames, width]``; cond: ``[B, width]``."""
        width = h.shape[-1]
        mod = nn.Dense(2 * width, kernel_init=nn.initializers.zeros, name="modulation")(nn.silu(cond))
        scale, shift = jnp.split(mod[:, None, None, :], 2, axis=-1)
        normed = nn.LayerNorm(use_bias=False, use_scale=False, epsilon=1e-6)(h)
        return normed * (1.0 + scale) + shift


def _split_heads(h: jnp.ndarray, heads: int) -> jnp.ndarray:
    """``[B, 2, F, width]`` → ``[B, 2, F, heads, width/heads]``."""
    return h.reshape(h.shape[:-1] + (heads, h.shape[-1] // heads))


def _attention(q: jnp.ndarray, k: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """Plain softmax attention over frames; q, k, v: ``[B, 2, F, heads, head_dim]`` → same."""
    scores = jnp.einsum("bpqhd,bpkhd->bphqk", q, k) / math.sqrt(q.shape[-1])
    weights = jax.nn.softmax(scores, axis=-1)
    return jnp.einsum("bphqk,bpkhd->bpqhd", weights, v)


class CooperativeBlock(nn.Module):
    """Self-attention, cross-attention to the other person, feed-forward; shared by both persons."""

    config: DenoiserConfig

    @nn.compact
    def __call__(self, h: jnp.ndarray, cond: jnp.ndarray, deterministic: bool) -> jnp.ndarray:
        """h: ``[B, 2, frames, width]`` (both persons' previous states); cond ``[B, width]``."""
        cfg = self.config
        width, heads = cfg.width, cfg.heads
        drop = nn.Dropout(cfg.dropout)

        # Self-attention over each person's own frames (persons are a batch axis here).
        a = AdaLayerNorm(name="self_norm")(h, cond)
        q, k, v = jnp.split(nn.Dense(3 * width, name="self_qkv")(a), 3, axis=-1)
        a = _attention(_split_heads(q, heads), _split_heads(k, heads), _split_heads(v, heads))
        a = nn.Dense(width, name="self_out")(a.reshape(h.shape))
        h1 = h + drop(a, deterministic=deterministic)

        # Cross-attention: queries from this person, keys/values from the other person's
        # state at the block input, so both persons are updated from the previous layer.
        q = nn.Dense(width, name="cross_q")(AdaLayerNorm(name="cross_norm_q")(h1, cond))
        kv = nn.Dense(2 * width, name="cross_kv")(AdaLayerNorm(name="cross_norm_kv")(h, cond))
        k, v = jnp.split(kv[:, ::-1], 2, axis=-1)  # reverse the person axis: read the partner
        c = _attention(_split_heads(q, heads), _split_heads(k, heads), _split_heads(v, heads))
        c = nn.Dense(width, name="cross_out")(c.reshape(h.shape))
        h2 = h1 + drop(c, deterministic=deterministic)

        f = AdaLayerNorm(name="ffn_norm")(h2, cond)
        f = nn.gelu(nn.Dense(cfg.ffn, name="ffn_in")(f))
        f = drop(f, deterministic=deterministic)
        f = nn.Dense(width, name="ffn_out")(f)
        return h2 + drop(f, deterministic=deterministic)


class InteractionDenoiser(nn.Module):
    """``g(x_t, t, motion_type) -> x0``: predicts the clean two-person window (docs/METHOD.md §3)."""

    config: DenoiserConfig

    @nn.compact
    def __call__(
        self, x: jnp.ndarray, t: jnp.ndarray, motion_type: jnp.ndarray, deterministic: bool = True
    ) -> jnp.ndarray:
        """x: ``[B, 2, frames, feature_dim]`` noisy, normalised; t: ``[B]`` int diffusion step;
        motion_type: ``[B]`` int in ``[0, num_motion_types]`` (the last is the null type).
        Returns x0_pred ``[B, 2, frames, feature_dim]``. Dropout needs the ``"dropout"`` rng
        when ``deterministic`` is False."""
        cfg = self.config
        chex.assert_rank(x, 4)
        batch, persons, frames, features = x.shape
        if persons != 2 or features != cfg.feature_dim:
            raise ValueError(f"InteractionDenoiser: x must be [B, 2, frames, {cfg.feature_dim}], got {x.shape}")
        if frames > cfg.max_frames:
            raise ValueError(f"InteractionDenoiser: {frames} frames exceed max_frames={cfg.max_frames}")
        chex.assert_shape([t, motion_type], (batch,))

        # Conditioning vector: timestep MLP + motion-type embedding (null row for CFG).
        temb = sinusoidal_embedding(t, cfg.width)
        temb = nn.Dense(cfg.time_hidden, name="time_in")(temb)
        temb = nn.Dense(cfg.width, name="time_out")(nn.silu(temb))
        cond = temb + nn.Embed(cfg.num_motion_types + 1, cfg.width, name="motion_type")(motion_type)

        h = nn.Dense(cfg.width, name="input_proj")(x)  # shared by both persons
        if cfg.positional == "learned":
            table = self.param("positions", nn.initializers.normal(0.02), (cfg.max_frames, cfg.width))
            h = h + table[:frames]
        else:
            h = h + sinusoidal_embedding(jnp.arange(frames), cfg.width)
        h = nn.Dropout(cfg.dropout)(h, deterministic=deterministic)

        for i in range(cfg.blocks):
            h = CooperativeBlock(cfg, name=f"block_{i}")(h, cond, deterministic)

        h = AdaLayerNorm(name="final_norm")(h, cond)
        # Zero-initialised output projection: the untrained model predicts x0 = 0 (the data mean).
        return nn.Dense(cfg.feature_dim, kernel_init=nn.initializers.zeros, name="output_proj")(h)


@dataclass(frozen=True)
class DenoiserApply:
    """``(params, x [B, 2, F, 262], t [B], motion_type [B]) -> x0`` in inference mode.

    Hashable and compared by ``config``, so it can be a static field of a pytree (``Net``): two
    networks of one size share their compiled programs.
    """

    config: DenoiserConfig

    def __call__(self, params, x: jnp.ndarray, t: jnp.ndarray, motion_type: jnp.ndarray) -> jnp.ndarray:
        return InteractionDenoiser(self.config).apply(params, x, t, motion_type, deterministic=True)


def init_params(config: DenoiserConfig, key: jax.Array, frames: int = 16):
    """Initialise the denoiser's parameters (shapes do not depend on ``frames``).

    Jit-compiled: eager flax initialisation dispatches op by op and is several times slower."""
    return _init_params_jit(config, key, frames)


@partial(jax.jit, static_argnums=(0, 2))
def _init_params_jit(config: DenoiserConfig, key: jax.Array, frames: int):
    x = jnp.zeros((1, 2, frames, config.feature_dim), jnp.float32)
    t = jnp.zeros((1,), jnp.int32)
    return InteractionDenoiser(config).init(key, x, t, t, deterministic=True)


def count_params(params) -> int:
    """Number of scalar parameters in a pytree."""
    return int(sum(np.prod(np.shape(leaf)) for leaf in jax.tree_util.tree_leaves(params)))


def flops_per_forward(config: DenoiserConfig, frames: int) -> int:
    """Analytic matmul FLOPs (2 per multiply-add) of one forward pass for ONE two-person sample.

    Counts Dense layers, attention scores and attention-weighted values; ignores softmax,
    norms, activations and adds (all O(frames · width), small next to the matmuls).
    """
    d, f, n_in, ffn = config.width, frames, config.feature_dim, config.ffn
    mm = lambda m, k, n: 2 * m * k * n  # noqa: E731  [m, k] @ [k, n]
    tokens = 2 * f  # both persons' frames
    cond = mm(1, d, config.time_hidden) + mm(1, config.time_hidden, d)
    adaln = lambda: mm(1, d, 2 * d)  # noqa: E731  one modulation Dense per AdaLN
    attention_core = 2 * mm(f, d, f)  # scores q·k and weights·v, summed over heads, per person
    block = (
        4 * adaln()
        + mm(tokens, d, 3 * d) + 2 * attention_core + mm(tokens, d, d)  # self-attention
        + mm(tokens, d, d) + mm(tokens, d, 2 * d) + 2 * attention_core + mm(tokens, d, d)  # cross
        + mm(tokens, d, ffn) + mm(tokens, ffn, d)  # feed-forward
    )
    io = mm(tokens, n_in, d) + adaln() + mm(tokens, d, n_in)
    return int(cond + config.blocks * block + io)
