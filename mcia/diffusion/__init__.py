"""Two-character interaction diffusion (SPEC §3): noise schedule, cooperative denoiser, DDIM sampler."""

from mcia.diffusion.denoiser import (
    DenoiserConfig,
    InteractionDenoiser,
    count_params,
    flops_per_forward,
    init_params,
)
from mcia.diffusion.schedule import Schedule, cosine_schedule, ddim_step, ddim_timesteps, q_sample

__all__ = [
    "DenoiserConfig",
    "InteractionDenoiser",
    "Schedule",
    "count_params",
    "cosine_schedule",
    "ddim_step",
    "ddim_timesteps",
    "flops_per_forward",
    "init_params",
    "q_sample",
]
