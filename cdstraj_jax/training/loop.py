"""The training loop: the train step over the epochs' batches, validation, checkpoints.

Two stages, as the paper trains (after CS-LSTM): ``train.mse_epochs`` epochs of MSE on the
target's future, then ``train.nll_epochs`` epochs of the bivariate-Gaussian NLL; the maneuver
cross-entropy and the diffusion ε-loss are added in both, each weighted in the config.

:func:`train` composes the pieces, each in its own module:

* :mod:`~cdstraj_jax.training.step`: the jitted train step and its traced
  :class:`~cdstraj_jax.training.step.Hyperparams` (compiled once per architecture and
  stage, whatever the seed, learning rate, loss weights or diffusion schedule);
* :mod:`~cdstraj_jax.training.state`: the ``TrainState`` and its moving average;
* :mod:`~cdstraj_jax.training.feed`: an epoch's batches, mirrored, on the devices;
* :mod:`~cdstraj_jax.training.epochs`: a session's epochs (steps, validation, interrupts);
* :mod:`~cdstraj_jax.training.policy`: the best checkpoint and early stopping;
* :mod:`~cdstraj_jax.training.runs`: the workdir, its config record, loading a run;
* :mod:`~cdstraj_jax.training.logs`: ``metrics.jsonl``, TensorBoard and the progress bar.

Everything that decides a run's outcome is a pure function of the config: the batch order of
epoch ``e`` is ``SampleDataset.batches(seed=train.seed, epoch=e)``, the key of step ``s`` is
``fold_in(key(train.seed), s)``, and the mirror augmentation of batch ``b`` of epoch ``e`` is
drawn from ``default_rng([seed, e, b])``. So a run that is interrupted and resumed from a
checkpoint (which stores the step and the position in the data) ends with exactly the
parameters of an uninterrupted run.

Several processes (hosts, :mod:`cdstraj_jax.training.distributed`) train as one: the mesh spans
every process's devices, process ``p`` reads only reader ``p``'s part of each global batch
(``SampleDataset.batches(num_readers=P, reader_index=p)``) and feeds its own devices with it,
and a ``P``-process run visits the same global batches, and ends with the same parameters, as
a one-process run with ``train.data_readers=P``.

Validation scores the parameters with :func:`cdstraj_jax.evaluation.evaluate.evaluate_params`,
which this module passes to the session; that import is one-way (evaluation loads runs
through :mod:`~cdstraj_jax.training.runs` and never imports this module).
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import jax

from cdstraj_jax.config import Config
from cdstraj_jax.config_rules import validate as validate_config
from cdstraj_jax.data.sample_dataset import SampleDataset
from cdstraj_jax.errors import InputError
from cdstraj_jax.evaluation.evaluate import evaluate_params
from cdstraj_jax.io import LOCK_NAME, directory_lock
from cdstraj_jax.training import distributed
from cdstraj_jax.training.checkpoint import Checkpointer
from cdstraj_jax.training.epochs import Session
from cdstraj_jax.training.feed import check_split, data_readers, device_batch, train_batch
from cdstraj_jax.training.logs import open_log, open_progress
from cdstraj_jax.training.policy import Selection
from cdstraj_jax.training.runs import has_checkpoint, init_from_run, prepare_workdir
from cdstraj_jax.training.state import ema_decay_at, ema_update, init_state
from cdstraj_jax.training.step import (
    TRACE_COUNTS,
    compiled_steps,
    make_loss_fn,
    make_optimizer,
    make_train_step,
    place,
)

# What other code reaches through this module (the loop's names before it was split).
__all__ = [
    "TRACE_COUNTS",
    "compiled_steps",
    "data_readers",
    "ema_decay_at",
    "ema_update",
    "has_checkpoint",
    "init_from_run",
    "init_state",
    "make_loss_fn",
    "make_optimizer",
    "make_train_step",
    "place",
    "train",
    "train_batch",
]

_device_batch = device_batch  # the name the benchmark scripts use


def train(cfg: Config, workdir: str, data_dir: str, **kwargs) -> dict:
    """Trains ``cfg`` on the samples in ``data_dir`` into ``workdir`` (see :func:`_train`),
    holding the workdir's lock (:func:`cdstraj_jax.io.directory_lock`): a second ``train`` on
    the same workdir is refused in one line while this one runs. In a multi-process run
    process 0 holds it. A workdir that this call made and left empty is removed."""
    workdir = Path(workdir)
    validate_config(cfg)  # built in Python, not through override(): checked here
    if not distributed.is_primary():
        return _train(cfg, workdir, data_dir, **kwargs)
    created = not workdir.exists()
    try:
        with directory_lock(workdir, "cdstraj train"):
            return _train(cfg, workdir, data_dir, **kwargs)
    except BaseException:
        if created and workdir.is_dir() and {p.name for p in workdir.iterdir()} <= {LOCK_NAME}:
            shutil.rmtree(workdir, ignore_errors=True)
        raise


def _open_samples(data_dir, cfg: Config, *, need_val: bool) -> SampleDataset:
    """The run's samples, checked against its data config; a training split, and a validation
    split where ``need_val``."""
    ds = SampleDataset(data_dir)
    ds.check_compatible(cfg.data)
    check_split(ds, cfg.data)
    if ds.num_samples("train") == 0:
        raise InputError(data_dir, "split 'train' has no samples")
    if need_val and ds.num_samples("val") == 0:
        raise InputError(
            data_dir,
            "split 'val' has no samples to pick the best checkpoint "
            "(train.checkpoint_selection 'last' trains without one)",
        )
    return ds


def _train(
    cfg: Config,
    workdir: str,
    data_dir: str,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after_steps: int | None = None,
) -> dict:
    """Trains ``cfg`` on the samples in ``data_dir``; checkpoints and logs into ``workdir``.

    Args:
        stop_after_steps: stop (as an interrupt would: checkpoint, clean exit) once this many
            steps have been taken in total — for tests and for splitting a run.

    In a multi-process run (:func:`cdstraj_jax.training.distributed.initialize` first) every
    process calls this with the same arguments and one shared ``workdir`` (a file system that
    every process sees: orbax writes each checkpoint's arrays once, from the processes that
    hold them, and process 0 its metadata); process 0 alone writes ``config.json``, the
    metrics, TensorBoard and the progress bar. Each process validates on its own with its copy
    of the (replicated) parameters, so every process takes the same checkpoint and stopping
    decisions.

    Returns:
        A summary: ``status`` (``"done"``, ``"early_stopped"`` or ``"interrupted"``),
        ``step``, ``best``, the workdir, and ``train_s``: this run's wall time in seconds over
        all of its sessions (a resumed run adds the time up to its last checkpoint, which is
        where it resumed from; the work an interruption discards is not counted).

    Raises:
        InputError: bad data, config, workdir or checkpoint — before any training work.
        TrainingDiverged: a non-finite loss or gradient (the last good checkpoint is kept).
    """
    t_start = time.perf_counter()
    workdir, tc = Path(workdir), cfg.train
    selection = Selection.of(cfg)
    ds = _open_samples(data_dir, cfg, need_val=not selection.select_last)
    devices = distributed.global_devices()
    if len(devices) > 1 and tc.batch_size % len(devices):
        raise InputError(
            None, f"train.batch_size {tc.batch_size} is not divisible by {len(devices)} devices"
        )
    readers, primary = data_readers(cfg), distributed.is_primary()
    reader_index = jax.process_index() if jax.process_count() > 1 else None
    epochs = tc.mse_epochs + tc.nll_epochs
    total_steps = epochs * ds.num_batches("train", tc.batch_size, num_readers=readers)
    opt, mesh, steps = compiled_steps(cfg, total_steps, devices)
    state = init_state(cfg, opt)  # the structure to restore into, too
    if tc.init_from is not None and not resume:
        state = init_from_run(state, opt, tc.init_from, tc.init_from_checkpoint)
    prepare_workdir(workdir, cfg, resume=resume, write_config=primary)
    # Every process has checked the workdir before any makes its checkpoint directories.
    distributed.barrier("cdstraj:prepare_workdir")
    # A fresh and a restored state (and the hyperparameters, which compiled_steps placed)
    # reach the jitted step with the same committed sharding (``place``), or the first step
    # after a resume compiles again; the restore reads into the target's sharding (across
    # processes: every process its devices' copy).
    session = Session(
        cfg=cfg,
        workdir=workdir,
        ds=ds,
        ckpt=Checkpointer(workdir, max_to_keep=tc.keep_checkpoints),
        selection=selection,
        steps=steps,
        batches=train_batch,
        validate_fn=evaluate_params,
        mesh=mesh,
        # One reader's run calls train_batch as it did before readers existed.
        reading={} if readers == 1 else {"num_readers": readers, "reader_index": reader_index},
        readers=readers,
        total_steps=total_steps,
        state=place(state, devices),
        t_start=t_start,
    )
    try:
        if resume:
            session.resume()
        session.state = place(session.state, devices)
        session.step = int(session.state.step)
        session.log = open_log(workdir, tensorboard=tc.tensorboard, primary=primary)
        session.bar = open_progress(total_steps, session.step, show=progress and primary)
        status, stopped_by = session.run_epochs(stop_after_steps)
        best = session.ckpt.best_value()
    finally:
        session.bar.close()
        session.log.close()
        session.ckpt.close()
    return {
        "status": status,
        "step": session.step,
        "total_steps": total_steps,
        "workdir": str(workdir),
        # Under "last" no validation value picks the checkpoint: nothing to report as best.
        "best": {} if selection.select_last else {tc.best_metric: best},
        "checkpoint_selection": tc.checkpoint_selection,
        "train_s": session.train_s(),
        # The signal that stopped the run ("SIGTERM", "SIGINT"; None otherwise).
        "signal": stopped_by,
    }
