"""NGSIM: the paper's highway setting, on the CommonRoad US-101 scenes of ../shared/data.

Model: the full CDSTraj at the STDAN/BAT sizes (``ModelConfig()`` defaults: embedding 32,
encoder LSTM 64, 4 heads of 48, decoder LSTM 128, context transformer d=128 × 2, noise
estimator 3 × 256; diffusion 100 steps, linear 1e-4 → 5e-2, K = 20 at inference, DDIM-10).
Training: Adam(W) at 1e-3 with batch 64 as CS-LSTM/STDAN; CS-LSTM's two stages (MSE, then
NLL). The CommonRoad scenes last ~8 s, so the split is by scene with this fixed list. Training
windows take a ``t0`` every 0.2 s (every other NGSIM frame), which keeps an epoch to a couple
of minutes on 2 cores; validation and test windows take every 0.1 s frame, as CS-LSTM scores.

    cdstraj convert commonroad ../shared/data/commonroad-ngsim/us101 --out us101.parquet
    cdstraj windows us101.parquet --config configs/ngsim.py --out us101-samples
    cdstraj train --config configs/ngsim.py --workdir runs/ngsim --data us101-samples
    cdstraj evaluate --workdir runs/ngsim --data us101-samples --split test --json

For the raw NGSIM files (``cdstraj convert ngsim``) set ``data.split_scenes`` to the recordings
(e.g. ``--set 'data.split_scenes=null'`` for the hashed 70/10/20 split).
"""

from cdstraj_jax.config import Config, DataConfig, ModelConfig, TrainConfig

US101_SPLIT = (
    (
        "test",
        (
            "USA_US101-3_1_T-1",
            "USA_US101-8_1_T-1",
            "USA_US101-14_1_T-1",
            "USA_US101-20_1_T-1",
            "USA_US101-25_1_T-1",
        ),
    ),
    ("val", ("USA_US101-6_1_T-1", "USA_US101-12_1_T-1", "USA_US101-27_1_T-1")),
    (
        "train",
        (
            "USA_US101-1_1_T-1",
            "USA_US101-2_1_T-1",
            "USA_US101-3_5_T-1",
            "USA_US101-4_1_T-1",
            "USA_US101-9_1_T-1",
            "USA_US101-10_1_T-1",
            "USA_US101-11_1_T-1",
            "USA_US101-15_1_T-1",
            "USA_US101-16_1_T-1",
            "USA_US101-18_1_T-1",
            "USA_US101-21_1_T-1",
            "USA_US101-23_1_T-1",
            "USA_US101-24_1_T-1",
            "USA_US101-28_1_T-1",
        ),
    ),
)


def get_config() -> Config:
    return Config(
        name="ngsim",
        data=DataConfig(t0_stride=2, eval_t0_stride=1, split_scenes=US101_SPLIT),
        # The constant-velocity base from the last history step: on these scenes it beats
        # the 3-frame average on every split (benchmarks/cv_lookback.py), and fine-tuned from
        # SUMO it won on validation at both seeds tried (docs/results.md). The residual as
        # per-frame increments: on the 5 pooled folds by scene it is better at every horizon
        # (+7.8 % at 1 s, where the plain residual lost to CV; docs/results.md).
        model=ModelConfig(cv_lookback_frames=1, residual_increments=True),
        train=TrainConfig(
            batch_size=64,
            learning_rate=1e-3,
            mse_epochs=3,
            # 9, not 5: fine-tuned from SUMO at seeds 1 and 2, both 5-epoch runs had their best
            # validation at their last epoch; with 9 the two-seed mean is 2-3 % better on
            # validation at 2-3 s (cdstraj compare, docs/results.md). Patience 3 still stops
            # a run that has stopped improving.
            nll_epochs=9,
            warmup_steps=200,
            mirror_prob=0.5,
            checkpoint_every_steps=500,
            val_num_units=8,
            early_stopping_patience=3,
        ),
    )
