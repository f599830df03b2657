"""Typed, frozen configuration.

Every size and switch of the project lives in one of the dataclasses of
:mod:`~cdstraj_jax.config.sections`. The files in ``configs/`` build a :class:`Config` with
``get_config()`` (:func:`load_config`); the CLI's ``--set key=value`` overrides go through
:func:`override`, which rejects keys that do not exist (:mod:`~cdstraj_jax.config.overrides`).
A run saves its config as a record (:func:`to_record`) that :func:`from_dict` reads back in
any format (:mod:`~cdstraj_jax.config.records`); :func:`ablation` and :func:`refit` derive the
results tables' variants (:mod:`~cdstraj_jax.config.variants`).

Every name is importable from here (``from cdstraj_jax.config import Config, override``).
"""

from cdstraj_jax.config.overrides import load_config, override
from cdstraj_jax.config.records import (
    ADDED_KEYS,
    CONFIG_FORMAT,
    FORMAT_1_NULLS,
    config_diff,
    from_dict,
    migrate,
    to_dict,
    to_record,
)
from cdstraj_jax.config.sections import (
    Config,
    DataConfig,
    DiffusionConfig,
    ModelConfig,
    TrainConfig,
)
from cdstraj_jax.config.variants import ABLATIONS, ablation, refit

__all__ = [
    "ABLATIONS",
    "ADDED_KEYS",
    "CONFIG_FORMAT",
    "FORMAT_1_NULLS",
    "Config",
    "DataConfig",
    "DiffusionConfig",
    "ModelConfig",
    "TrainConfig",
    "ablation",
    "config_diff",
    "from_dict",
    "load_config",
    "migrate",
    "override",
    "refit",
    "to_dict",
    "to_record",
]
