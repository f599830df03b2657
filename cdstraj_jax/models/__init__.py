"""The CDSTraj network (Flax NNX modules behind a functional ``init`` / ``apply`` / ``predict``)."""

from cdstraj_jax.models.cdstraj import (
    Params,
    apply,
    architecture,
    build,
    default_sampler,
    default_sampling,
    default_schedule,
    graphdef,
    init,
    model_inputs,
    module,
    param_count,
    predict,
)
from cdstraj_jax.models.decoder import (
    NUM_LAT,
    NUM_LON,
    NUM_MODES,
    gaussian_params,
    mode_index,
    mode_onehots,
)
from cdstraj_jax.models.geometry import constant_velocity
from cdstraj_jax.models.mixture import sample_trajectories
from cdstraj_jax.models.network import Architecture, CDSTraj
from cdstraj_jax.models.outputs import Outputs

__all__ = [
    "NUM_LAT",
    "NUM_LON",
    "NUM_MODES",
    "Architecture",
    "CDSTraj",
    "Outputs",
    "Params",
    "apply",
    "architecture",
    "build",
    "constant_velocity",
    "default_sampler",
    "default_sampling",
    "default_schedule",
    "gaussian_params",
    "graphdef",
    "init",
    "mode_index",
    "mode_onehots",
    "model_inputs",
    "module",
    "param_count",
    "predict",
    "sample_trajectories",
]
