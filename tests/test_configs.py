"""The config files of configs/: each loads as a typed Config and they agree where they must."""

from __future__ import annotations

import dataclasses

import pytest

from cdstraj_jax.config import Config, load_config
from tests.conftest import REPO

MODEL_CONFIGS = ("demo.py", "ngsim.py", "highd.py", "mocad.py")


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
    assert ngsim.model.cv_lookback_frames == 1
    assert (ngsim.train.mse_epochs, ngsim.train.nll_epochs) == (3, 9)
