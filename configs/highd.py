"""highD: the paper's second highway data set (``cdstraj convert highd DIR/XX_tracks.csv``).

The paper's model at its default sizes (``ModelConfig()``, with the 3-frame constant-velocity
base: ``configs/ngsim.py``'s 1-frame base was chosen on the US-101 scenes and is not carried
over untested) and CS-LSTM's two training stages, at batch 128 with 5 NLL epochs and
patience 2. highD has 60 recordings of ~17 min at 25 Hz (resampled to the 10 Hz base grid):
splits are by recording with the hashed 70/10/20 split, and a ``t0`` every 0.4 s keeps the
sample count near the NGSIM lineage's (the recordings are long and dense). highD data must be
requested from its authors; it is not available here, so none of these settings is tuned.
"""

from cdstraj_jax.config import Config, DataConfig, TrainConfig


def get_config() -> Config:
    return Config(
        name="highd",
        data=DataConfig(t0_stride=4),
        train=TrainConfig(
            batch_size=128,
            learning_rate=1e-3,
            mse_epochs=3,
            nll_epochs=5,
            warmup_steps=500,
            mirror_prob=0.5,
            checkpoint_every_steps=2000,
            val_max_batches=50,
            val_num_units=8,
            early_stopping_patience=2,
        ),
    )
