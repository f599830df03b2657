"""The config files of configs/: each loads as a typed Config and they agree where they must."""

from __future__ import annotations

import dataclasses

import pytest

from cdstraj_jax.config import Config, load_config, override, refit
from cdstraj_jax.errors import InputError
from tests.conftest import REPO

MODEL_CONFIGS = ("demo.py", "ngsim.py", "ngsim_refit.py", "highd.py", "mocad.py")


@pytest.mark.parametrize("name", MODEL_CONFIGS)
def test_config_file_loads_as_a_frozen_config(name):
    cfg = load_config(str(REPO / "configs" / name))
    assert isinstance(cfg, Config)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.name = "other"  # type: ignore[misc]


def test_urban_config_trains_the_ngsim_model_on_its_own_scenes():
    ngsim = load_config(str(REPO / "configs" / "ngsim.py"))
    urban = load_config(str(REPO / "configs" / "mocad.py"))
    assert urban.model == ngsim.model and urban.train == ngsim.train
    assert urban.data.split_scenes != ngsim.data.split_scenes
    # chosen on the NGSIM training and validation windows (docs/results.md)
    assert ngsim.model.cv_lookback_frames == 1 and ngsim.model.residual_increments
    assert (ngsim.train.mse_epochs, ngsim.train.nll_epochs) == (3, 9)


def test_refit_trains_the_ngsim_recipe_on_train_and_val_scenes():
    ngsim = load_config(str(REPO / "configs" / "ngsim.py"))
    cfg = load_config(str(REPO / "configs" / "ngsim_refit.py"))
    before, after = dict(ngsim.data.split_scenes), dict(cfg.data.split_scenes)
    assert after["test"] == before["test"]
    assert after["train"] == before["train"] + before["val"] and after["val"] == ()
    assert len(after["train"]) == 17
    # Only the split, the checkpoint choice and early stopping change: the recipe is the one
    # chosen on validation.
    assert cfg.model == ngsim.model and cfg.diffusion == ngsim.diffusion
    assert cfg.train == dataclasses.replace(
        ngsim.train, checkpoint_selection="last", early_stopping_patience=None
    )
    assert dataclasses.replace(cfg.data, split_scenes=None) == dataclasses.replace(
        ngsim.data, split_scenes=None
    )


def test_refit_needs_a_listed_validation_split():
    with pytest.raises(InputError, match="split_scenes is null"):
        refit(Config())
    no_val = override(Config(), ['data.split_scenes=[["train", ["a"]], ["test", ["b"]]]'])
    with pytest.raises(InputError, match="no 'val' scene"):
        refit(no_val)
