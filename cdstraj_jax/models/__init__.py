"""The CDSTraj network (Flax NNX modules behind a functional ``init`` / ``apply`` / ``predict``)."""

from cdstraj_jax.models.cdstraj import (
    CDSTraj,
    Outputs,
    Params,
    apply,
    build,
    constant_velocity,
    graphdef,
    init,
    make_schedule,
    model_inputs,
    module,
    param_count,
    predict,
)
from cdstraj_jax.models.decoder import NUM_LAT, NUM_LON, NUM_MODES, mode_index, mode_onehots
from cdstraj_jax.models.mixture import sample_trajectories

__all__ = [
    "NUM_LAT",
    "NUM_LON",
    "NUM_MODES",
    "CDSTraj",
    "Outputs",
    "Params",
    "apply",
    "build",
    "constant_velocity",
    "graphdef",
    "init",
    "make_schedule",
    "mode_index",
    "mode_onehots",
    "model_inputs",
    "module",
    "param_count",
    "predict",
    "sample_trajectories",
]
