"""Characterized-diffusion core: noise schedules, forward process and K-sample reverse sampling.

Everything here is a pure function of arrays or a frozen PyTree value (a schedule, a sampler),
independent of the rest of the package, which it does not import; errors are plain
``ValueError``/``TypeError``; see
``docs/architecture.md`` ("Diffusion core") for the mapping from the paper's equations to code.
"""

from cdstraj_jax.diffusion.process import (
    PREDICTIONS,
    as_eps,
    clip_denoised,
    denoising_loss,
    eps_from_prediction,
    eps_loss,
    extract,
    posterior,
    predict_x0,
    prediction_target,
    q_sample,
)
from cdstraj_jax.diffusion.samplers import (
    DDIM,
    DDPM,
    SAMPLER_NAMES,
    TIMESTEP_SPACINGS,
    Sampler,
    affine_update,
    inference_timesteps,
    sampler_from_name,
)
from cdstraj_jax.diffusion.sampling import (
    merge_static,
    sample,
    split_sampler,
    split_static,
    standard_normal,
)
from cdstraj_jax.diffusion.schedules import (
    BETA_SCHEDULES,
    Schedule,
    cosine_betas,
    linear_betas,
    make_schedule,
    quadratic_betas,
    register_beta_schedule,
    schedule_from_betas,
    sigmoid_betas,
)

__all__ = [
    "BETA_SCHEDULES",
    "PREDICTIONS",
    "DDIM",
    "DDPM",
    "SAMPLER_NAMES",
    "Sampler",
    "Schedule",
    "affine_update",
    "as_eps",
    "clip_denoised",
    "cosine_betas",
    "denoising_loss",
    "eps_from_prediction",
    "eps_loss",
    "extract",
    "inference_timesteps",
    "TIMESTEP_SPACINGS",
    "linear_betas",
    "make_schedule",
    "merge_static",
    "posterior",
    "predict_x0",
    "prediction_target",
    "q_sample",
    "quadratic_betas",
    "register_beta_schedule",
    "sample",
    "sampler_from_name",
    "split_sampler",
    "split_static",
    "schedule_from_betas",
    "sigmoid_betas",
    "standard_normal",
]
