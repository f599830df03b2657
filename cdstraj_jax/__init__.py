"""cdstraj-jax: a JAX/Flax functional reimplementation of CDSTraj (IJCAI 2024).

The public API, re-exported here (JAX-backed names are imported on first use, so the data
tools and the CLI start without loading JAX):

* config: :class:`Config`, :class:`DataConfig`, :class:`ModelConfig`,
  :class:`DiffusionConfig`, :class:`TrainConfig`, :func:`load_config`, :func:`override`,
  :func:`ablation`, :func:`refit`
* data: :func:`read_tracks`, :func:`write_tracks`, :func:`make_track_table`,
  :func:`write_samples`, :class:`SampleDataset`, :func:`mirror_batch`
* diffusion: :mod:`diffusion` (``make_schedule``, ``q_sample``, ``sample``, ``eps_loss``, ...)
* model: :func:`init`, :func:`apply`, :func:`predict`, :class:`Outputs`,
  :func:`sample_trajectories` (K futures of each target from its maneuver mixture)
* training and evaluation: :func:`train`, :func:`evaluate_run`, :class:`MetricAccumulator`,
  :func:`compare_predictors` (vehicle-clustered bootstrap intervals)
* ensembles of runs: :func:`load_predictor`, :class:`Ensemble`, :func:`predict_members`
  (one ``vmap`` over the members' stacked parameters)
"""

import importlib

from cdstraj_jax.config import (
    Config,
    DataConfig,
    DiffusionConfig,
    ModelConfig,
    TrainConfig,
    ablation,
    load_config,
    override,
    refit,
)
from cdstraj_jax.data.augment import mirror_batch
from cdstraj_jax.data.dataset import write_samples
from cdstraj_jax.data.sample_dataset import SampleDataset
from cdstraj_jax.data.schema import make_track_table, read_tracks, write_tracks
from cdstraj_jax.errors import InputError, TrainingDiverged

__version__ = "0.1.0"

_LAZY = {
    "diffusion": ("cdstraj_jax.diffusion", None),
    "init": ("cdstraj_jax.models.cdstraj", "init"),
    "apply": ("cdstraj_jax.models.cdstraj", "apply"),
    "predict": ("cdstraj_jax.models.cdstraj", "predict"),
    "sample_trajectories": ("cdstraj_jax.models.mixture", "sample_trajectories"),
    "Outputs": ("cdstraj_jax.models.cdstraj", "Outputs"),
    "train": ("cdstraj_jax.training.loop", "train"),
    "evaluate_run": ("cdstraj_jax.evaluation.evaluate", "evaluate_run"),
    "MetricAccumulator": ("cdstraj_jax.evaluation.metrics", "MetricAccumulator"),
    "compare_predictors": ("cdstraj_jax.evaluation.evaluate", "compare_predictors"),
    "load_predictor": ("cdstraj_jax.evaluation.evaluate", "load_predictor"),
    "Ensemble": ("cdstraj_jax.evaluation.ensemble", "Ensemble"),
    "predict_members": ("cdstraj_jax.evaluation.ensemble", "predict_members"),
}


def __getattr__(name):
    if name in _LAZY:
        module, attr = _LAZY[name]
        mod = importlib.import_module(module)
        return mod if attr is None else getattr(mod, attr)
    raise AttributeError(f"module 'cdstraj_jax' has no attribute {name!r}")


__all__ = [
    "Config",
    "DataConfig",
    "DiffusionConfig",
    "InputError",
    "ModelConfig",
    "SampleDataset",
    "TrainConfig",
    "TrainingDiverged",
    "__version__",
    "ablation",
    "load_config",
    "make_track_table",
    "mirror_batch",
    "override",
    "read_tracks",
    "refit",
    "write_samples",
    "write_tracks",
    *_LAZY,
]
