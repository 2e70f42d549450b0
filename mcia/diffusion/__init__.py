"""Two-character interaction diffusion (docs/METHOD.md §3): noise schedule, cooperative denoiser, DDIM sampler."""

from mcia.diffusion.denoiser import (
    DenoiserConfig,
    InteractionDenoiser,
    count_params,
    flops_per_forward,
    init_params,
)
from mcia.diffusion.sampler import (
    SamplerConfig,
    guide,
    inpaint,
    make_denoise_fn,
    make_sampler,
    predict_x0,
    sample,
)
from mcia.diffusion.schedule import Schedule, cosine_schedule, ddim_step, ddim_timesteps, dpmpp_2m_step, q_sample

__all__ = [
    "DenoiserConfig",
    "InteractionDenoiser",
    "SamplerConfig",
    "Schedule",
    "count_params",
    "cosine_schedule",
    "ddim_step",
    "dpmpp_2m_step",
    "ddim_timesteps",
    "flops_per_forward",
    "guide",
    "init_params",
    "inpaint",
    "make_denoise_fn",
    "make_sampler",
    "predict_x0",
    "q_sample",
    "sample",
]
