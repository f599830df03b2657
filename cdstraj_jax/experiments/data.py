"""The experiments' data, made once per output folder: converted, windowed, cached.

Invocations split over processes (``--only`` one run each) share an output folder; a file lock
(:func:`locked`) makes the first one convert and window while the others wait, so no windowing
swaps a sample directory under another process's training.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from pathlib import Path

from cdstraj_jax.experiments.plan import DATASETS, shared_data


@contextlib.contextmanager
def locked(out: Path):
    """Holds an exclusive lock on ``out``'s data (``out/.data.lock``) while a block makes it,
    so invocations split over processes (``--only`` one run each) convert and window once: a
    second windowing would swap the directory under the first one's training."""
    import fcntl

    out.mkdir(parents=True, exist_ok=True)
    with open(out / ".data.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def prepare_data(name: str, out: Path, cfg) -> Path:
    """Converts and windows one data set (cached); returns the sample directory."""
    from cdstraj_jax.data.pipeline import convert, make_windows

    tracks, samples = out / "tracks.parquet", out / "samples"
    t0 = time.perf_counter()
    with locked(out):
        if not tracks.exists():
            inputs = [str(shared_data() / d) for d in DATASETS[name][1]]
            convert("commonroad", inputs, tracks)
        if not samples.exists():
            make_windows(tracks, samples, cfg.data)
    print(f"[{name}] data ready in {time.perf_counter() - t0:.1f} s", flush=True)
    return samples


def prepare_refit(out: Path, cfg) -> Path:
    """Windows the data set's tracks with a :func:`~cdstraj_jax.config.refit` config (the
    validation scenes in the training split, at its ``t0`` stride); cached."""
    from cdstraj_jax.data.pipeline import make_windows

    samples = out / "refit-samples"
    with locked(out):
        if not samples.exists():
            make_windows(out / "tracks.parquet", samples, cfg.data)
    return samples


def prepare_sumo(out: Path, cfg, tracks: str | None = None, t0_stride: int | None = None) -> Path:
    """Windows the pre-training tracks with ``cfg``'s windowing (hashed scene split).

    Args:
        tracks: a SUMO track table (``cdstraj simulate``); ``None``: the bundled free-flow highway
            (``sumo_highway.parquet``).
        t0_stride: the windows' ``t0`` stride (``None``: the config's). Simulated scenes
            give far more windows than a CommonRoad scene, so a coarser stride keeps the
            pre-training to a few hundred steps without dropping scenes.
    """
    from cdstraj_jax.data.bundled import SUMO_HIGHWAY, bundled_tracks_path
    from cdstraj_jax.data.pipeline import make_windows

    samples = out / "sumo-samples"
    with locked(out):
        if samples.exists():
            return samples
        data = dataclasses.replace(cfg.data, split_scenes=None)
        if t0_stride is not None:
            data = dataclasses.replace(data, t0_stride=t0_stride, eval_t0_stride=t0_stride)
        make_windows(bundled_tracks_path(SUMO_HIGHWAY) if tracks is None else tracks, samples, data)
    return samples
