"""The demo: the bundled congested SUMO data, trained in under 3 minutes on 2 CPU cores.

``cdstraj demo`` uses it; by hand::

    TRACKS=$(python -c "import cdstraj_jax.data.bundled as b; print(b.bundled_tracks_path())")
    cdstraj windows $TRACKS \
        --config configs/demo.py --out runs/demo/samples
    cdstraj train --config configs/demo.py --workdir runs/demo/train --data runs/demo/samples

Smaller than the paper's model (encoder 32, decoder 64, 2 × 128 noise estimator, the nearest
12 neighbours), a t0 every 0.7 s instead of every 0.1 s and one epoch per stage, so that the
whole job fits in 3 minutes; ``cdstraj_jax.demo.demo_config`` says why each choice.
"""

from cdstraj_jax.config import Config
from cdstraj_jax.demo import demo_config


def get_config() -> Config:
    return demo_config()
