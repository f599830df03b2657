"""MoCAD: the paper's urban data set (right-hand-drive campus roads; not public).

Brought in with the generic reader (``cdstraj convert tracks FILE --map ...``). Here the
urban NGSIM arterials (Lankershim, Peachtree; CommonRoad scenes in ../shared/data) stand in
for it. Urban traffic has no reliable lanes at intersections, so the neighbour grid and the
lateral maneuver fall back to lateral offsets where lanes are unknown; the model and the
training are those of ``configs/ngsim.py``. The split by scene is this fixed list (it is the
hashed 70/10/20 split of ``DataConfig.split_seed = 0``, written out).
"""

import dataclasses
from pathlib import Path

from cdstraj_jax.config import Config, DataConfig, load_config

URBAN_SPLIT = (
    (
        "test",
        (
            "USA_Lanker-1_13_T-1",
            "USA_Lanker-1_16_T-1",
            "USA_Lanker-1_8_T-1",
            "USA_Lanker-2_12_T-1",
            "USA_Lanker-2_19_T-1",
            "USA_Peach-4_3_T-1",
        ),
    ),
    ("val", ("USA_Lanker-1_17_T-1", "USA_Lanker-1_2_T-1", "USA_Lanker-2_15_T-1")),
    (
        "train",
        (
            "USA_Lanker-1_10_T-1",
            "USA_Lanker-1_11_T-1",
            "USA_Lanker-1_12_T-1",
            "USA_Lanker-1_4_T-1",
            "USA_Lanker-1_6_T-1",
            "USA_Lanker-1_9_T-1",
            "USA_Lanker-2_11_T-1",
            "USA_Lanker-2_13_T-1",
            "USA_Lanker-2_14_T-1",
            "USA_Lanker-2_17_T-1",
            "USA_Lanker-2_20_T-1",
            "USA_Lanker-2_24_T-1",
            "USA_Lanker-2_25_T-1",
            "USA_Lanker-2_4_T-1",
            "USA_Peach-1_1_T-1",
            "USA_Peach-3_1_T-1",
            "USA_Peach-3_2_T-1",
            "USA_Peach-4_1_T-1",
            "USA_Peach-4_4_T-1",
        ),
    ),
)


def get_config() -> Config:
    # The model and training are configs/ngsim.py's, read from there so they cannot drift.
    ngsim = load_config(Path(__file__).with_name("ngsim.py"))
    return dataclasses.replace(
        ngsim,
        name="mocad",
        data=DataConfig(t0_stride=2, eval_t0_stride=1, split_scenes=URBAN_SPLIT),
    )
