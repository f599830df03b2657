"""The training feed: an epoch's batches, mirrored, split over the readers and put on devices.

The batch order of epoch ``e`` is ``SampleDataset.batches(seed=train.seed, epoch=e)`` and the
mirror augmentation of batch ``b`` is drawn from ``default_rng([seed, e, b])``, so an epoch's
batches are a pure function of the config and the position in the data (a resumed run reads
what an uninterrupted one would). Process ``p`` of a multi-process run reads only reader
``p``'s rows of each global batch (:func:`train_batch`) and puts them on its own devices
(:func:`device_batch`).
"""

from __future__ import annotations

import json

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from cdstraj_jax.config import Config, DataConfig
from cdstraj_jax.data.augment import mirror_batch
from cdstraj_jax.data.sample_dataset import SampleDataset
from cdstraj_jax.data.sample_format import MANIFEST
from cdstraj_jax.errors import InputError
from cdstraj_jax.models import cdstraj as model

PREFETCH_BATCHES = 2
"""Device batches the training feed prepares ahead of the step."""


def train_batch(
    ds: SampleDataset,
    cfg: Config,
    epoch: int,
    start_batch: int = 0,
    *,
    num_readers: int = 1,
    reader_index: int | None = None,
):
    """The batches of one training epoch (with the deterministic mirror augmentation), as
    ``(b, batch)`` from batch ``start_batch`` on.

    Args:
        num_readers: the readers the epoch's shards are dealt to (``SampleDataset.batches``).
        reader_index: ``None``: the global batches (every reader's rows, reader 0 first);
            ``p``: only reader ``p``'s rows of each, as process ``p`` of a multi-process run
            feeds them. A sample is mirrored or not by its row in the global batch, so the
            readers together augment as the global batch is augmented.
    """
    tc = cfg.train
    offset = 0 if reader_index is None else reader_index * (tc.batch_size // num_readers)
    for b, batch in enumerate(
        ds.batches(
            "train",
            tc.batch_size,
            seed=tc.seed,
            epoch=epoch,
            start_batch=start_batch,
            num_readers=num_readers,
            reader_index=reader_index,
        ),
        start=start_batch,
    ):
        if tc.mirror_prob > 0:
            rng = np.random.default_rng([tc.seed, epoch, b])
            # This reader's rows of the global batch's draws (all of them for reader None).
            draws = rng.random(offset + len(batch["agent_id"]))[offset:]
            flip = draws < tc.mirror_prob
            mirrored = mirror_batch(
                batch, grid_lon_cells=cfg.data.grid_lon_cells, grid_lanes=cfg.data.grid_lanes
            )
            batch = {
                k: np.where(flip.reshape((-1,) + (1,) * (np.ndim(v) - 1)), mirrored[k], v)
                if k in mirrored and np.ndim(v) >= 1 and k not in ("scene", "dataset")
                else v
                for k, v in batch.items()
            }
        yield b, batch


def device_batch(batch: dict, mesh: Mesh | None):
    """The step's input arrays: ``batch`` as numpy without a mesh; with one, the global batch
    split over its ``data`` axis, of which ``batch`` holds this process's rows (all of them in
    a one-process run): ``jax.make_array_from_process_local_data``, so that each process puts
    only its own devices' rows.

    Raises:
        InputError: the batch lacks an array the step reads.
    """
    keys = model.TRAIN_KEYS + model.LOSS_KEYS
    missing = [k for k in keys if k not in batch]
    if missing:
        raise InputError(None, f"batch lacks {missing}")
    arrays = {k: np.asarray(batch[k]) for k in keys}
    if mesh is None:
        return arrays
    sharding = NamedSharding(mesh, P("data"))
    local = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)
    return {
        k: jax.make_array_from_process_local_data(
            sharding, v, (len(v) * mesh.devices.size // local, *v.shape[1:])
        )
        for k, v in arrays.items()
    }


def data_readers(cfg: Config) -> int:
    """The readers the training batches are read by: ``train.data_readers``, or one per
    process where it is None.

    Raises:
        InputError: fewer than one, ``train.batch_size`` does not divide by it, or a
            multi-process run asks for another count than its process count (process ``p``
            reads reader ``p``'s rows).
    """
    tc = cfg.train
    processes = jax.process_count()
    readers = processes if tc.data_readers is None else tc.data_readers
    if readers < 1:
        raise InputError(None, f"train.data_readers: value {readers} (at least 1, or null)")
    if tc.batch_size % readers:
        raise InputError(
            None, f"train.batch_size {tc.batch_size} is not divisible by {readers} data readers"
        )
    if processes > 1 and readers != processes:
        raise InputError(
            None,
            f"train.data_readers: value {readers} in a run of {processes} processes "
            "(each process reads one reader's rows; use null)",
        )
    return readers


def check_split(ds: SampleDataset, cfg: DataConfig) -> None:
    """Raises if the samples were windowed with another explicit scene split than ``cfg``'s
    (e.g. the ordinary windows trained with ``configs/ngsim_refit.py``, which would train on
    the training scenes only and call it a refit). Samples of a hashed split (``None``, as the
    SUMO pre-training windows) train under any config."""
    have = ds.manifest["data_config"].get("split_scenes")
    want = json.loads(json.dumps(cfg.split_scenes)) if cfg.split_scenes is not None else None
    if have is not None and want is not None and have != want:
        raise InputError(
            ds.path / MANIFEST,
            "field 'data_config.split_scenes': the samples were windowed with another scene "
            "split than the config's data.split_scenes (window them with this config)",
        )
