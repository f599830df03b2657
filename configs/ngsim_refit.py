"""NGSIM US-101, the final-model protocol: ``configs/ngsim.py`` trained on train + val.

The recipe is the one ``configs/ngsim.py`` chose on validation; here the three validation
scenes join the fourteen training scenes (at the training ``t0`` stride), nothing stops early,
and the last checkpoint is the one evaluated (:func:`cdstraj_jax.config.refit`). The test split
is the same five scenes, so a run is scored on the ordinary samples' test split:

    cdstraj windows us101.parquet --config configs/ngsim_refit.py --out us101-refit-samples
    cdstraj train --config configs/ngsim_refit.py --workdir runs/refit --data us101-refit-samples
    cdstraj evaluate --workdir runs/refit --data us101-samples --split test --json
"""

from pathlib import Path

from cdstraj_jax.config import Config, load_config, refit


def get_config() -> Config:
    return refit(load_config(Path(__file__).with_name("ngsim.py")))
