"""The epochs of one training session: the steps over the feed, validation, the epoch ends.

A :class:`Session` holds what a run's epochs share (the samples, the checkpointer, the
policy, the jitted steps bound to their hyperparameters) and the position they move (the
state, the step, the epoch and batch); :meth:`Session.run_epochs` trains to the end, an early
stop or an interrupt. SIGINT and SIGTERM are turned into a flag the steps check
(:class:`Interrupt`): the session saves a checkpoint and returns, so a resume continues where
it stopped.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from jax.sharding import Mesh

from cdstraj_jax.config import Config
from cdstraj_jax.data.loader import Prefetch
from cdstraj_jax.data.sample_dataset import SampleDataset
from cdstraj_jax.errors import InputError, TrainingDiverged
from cdstraj_jax.training import distributed
from cdstraj_jax.training.checkpoint import Checkpointer
from cdstraj_jax.training.feed import PREFETCH_BATCHES, device_batch
from cdstraj_jax.training.logs import MetricsLog, NoLog, NoProgress, Progress, StepRecords
from cdstraj_jax.training.policy import Selection
from cdstraj_jax.training.state import TrainState, copy
from cdstraj_jax.training.step import stage_of_epoch


class Interrupt:
    """Turns SIGINT/SIGTERM into a flag the loop checks between steps."""

    def __init__(self):
        self.flag = None

    def __enter__(self):
        self.old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self.old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: no handlers, no interruption
                pass
        return self

    def _handle(self, signum, frame):
        self.flag = signal.Signals(signum).name

    def __exit__(self, *exc):
        for sig, handler in self.old.items():
            signal.signal(sig, handler)


def diverged(step, loss, gnorm, ckpt, workdir, *, what="loss") -> TrainingDiverged:
    """The error of a non-finite ``loss`` (or gradient norm ``gnorm``) at ``step``, naming the
    last good checkpoint."""
    last = ckpt.latest_step()
    kept = (
        f"The last good checkpoint is step {last} in {workdir / 'checkpoints' / 'last'}"
        if last is not None
        else "No checkpoint was saved before it"
    )
    value = f"{what} {loss}" + ("" if gnorm is None else f", gradient norm {gnorm}")
    return TrainingDiverged(
        f"step {step}: {value}, or the update, is not finite; stopped (the update was not "
        f"applied). {kept}"
    )


@dataclasses.dataclass
class Session:
    """One session of a run (a fresh start or a resume): what its epochs share, and the
    position they move.

    ``batches`` is :func:`~cdstraj_jax.training.feed.train_batch` and ``validate_fn``
    :func:`~cdstraj_jax.evaluation.evaluate.evaluate_params` (the loop passes them in, so that
    this module imports nothing of evaluation).
    """

    cfg: Config
    workdir: Path
    ds: SampleDataset
    ckpt: Checkpointer
    selection: Selection
    steps: dict  # {stage: step(state, batch, base_key)}
    batches: Callable  # train_batch(ds, cfg, epoch, start_batch, **reading)
    validate_fn: Callable  # evaluate_params(params, ds, cfg, split, key, **kwargs) -> metrics
    mesh: Mesh | None
    reading: dict  # train_batch's reader arguments
    readers: int
    total_steps: int
    state: TrainState
    t_start: float
    prior_s: float = 0.0  # wall time of earlier sessions, up to the checkpoint resumed from
    step: int = 0
    epoch: int = 0
    start_batch: int = 0
    log: MetricsLog | NoLog = dataclasses.field(default_factory=NoLog)
    bar: Progress | NoProgress = dataclasses.field(default_factory=NoProgress)
    compiled: bool = False  # the step has run once (one program trains both stages)

    @property
    def epochs(self) -> int:
        return self.cfg.train.mse_epochs + self.cfg.train.nll_epochs

    def train_s(self) -> float:
        """This run's wall time so far, over all of its sessions."""
        return self.prior_s + time.perf_counter() - self.t_start

    def meta_at(self, epoch: int, batch: int) -> dict:
        """A checkpoint's metadata at the position ``(epoch, batch)``."""
        return {
            "epoch": epoch,
            "batch": batch,
            "step": self.step,
            "stage": stage_of_epoch(self.cfg, min(epoch, self.epochs - 1)),
            **self.selection.meta(),
            "train_s": self.train_s(),
            "readers": self.readers,
        }

    def resume(self) -> None:
        """The state and position of the newest checkpoint.

        Raises:
            InputError: the checkpoint was read with another number of data readers.
        """
        ckpt_readers = self.ckpt.read_meta().get("readers")
        if ckpt_readers is not None and ckpt_readers != self.readers:
            raise InputError(
                self.workdir,
                f"--resume: the run read its batches with {ckpt_readers} data reader(s), this "
                f"one would with {self.readers} (another batch order; set train.data_readers)",
            )
        self.state, meta = self.ckpt.restore(self.state)
        self.epoch, self.start_batch = int(meta["epoch"]), int(meta["batch"])
        # Early stopping continues where it was, so a resumed run stops where an
        # uninterrupted one would.
        self.selection.resume(meta)
        self.prior_s = float(meta.get("train_s", 0.0))

    def train_epoch(self, base_key, records: StepRecords, interrupt, stop_after) -> str | None:
        """Trains from ``(epoch, start_batch)`` to the epoch's end, or to an interrupt (then
        saved); returns the signal's name, ``"steps"`` (``stop_after`` reached) or None."""
        tc, stage = self.cfg.train, stage_of_epoch(self.cfg, self.epoch)
        # Reading, mirroring and the host-to-device copy run in a background thread, a batch
        # or two ahead of the step.
        batches = self.batches(self.ds, self.cfg, self.epoch, self.start_batch, **self.reading)
        feed = Prefetch(((b, device_batch(x, self.mesh)) for b, x in batches), PREFETCH_BATCHES)
        pending = None  # a periodic checkpoint waiting for its loss to be finite
        try:
            for b, batch in feed:
                first = not self.compiled
                if first:
                    self.bar.compiling(stage)
                self.state, metrics = self.steps[stage](self.state, batch, base_key)
                self.step += 1
                loss = float(metrics["loss"])
                if first:  # the compile is not training time: the rate and ETA leave it out
                    self.compiled = True
                    self.bar.compiled(stage)
                gnorm = float(metrics["grad_norm"])
                if not (bool(metrics["finite"]) and math.isfinite(gnorm)):
                    raise diverged(self.step, loss, gnorm, self.ckpt, self.workdir)
                if pending is not None:
                    # This step's loss was computed with the pending state's parameters: they
                    # are good, so it is saved (a state whose parameters give a non-finite
                    # loss, such as 1e30 after a huge step, is never saved).
                    self.ckpt.save(*pending)
                    pending = None
                # After an epoch's last batch the position is (epoch, steps_per_epoch), not
                # (epoch + 1, 0): a run resumed from there still validates this epoch.
                position = (self.epoch, b + 1)
                if self.step % tc.log_every_steps == 0 or self.step == self.total_steps:
                    self.log.write(records.record(self.step, self.epoch, stage, metrics))
                    self.bar.postfix(loss, stage, records.rate)
                self.bar.update()
                if self.step % tc.checkpoint_every_steps == 0:
                    pending = (self.step, copy(self.state), self.meta_at(*position))
                # Every process stops at the same step, whichever of them had the signal.
                stop = distributed.any_process(bool(interrupt.flag))
                if stop or (stop_after is not None and self.step >= stop_after):
                    self.ckpt.save(self.step, self.state, self.meta_at(*position))
                    return interrupt.flag or "steps"
            # A pending checkpoint is of this last step, which the epoch's end saves (after its
            # validation).
            return None
        finally:
            feed.close()  # stops its thread wherever the loop left

    def validate(self, val_key, validate: bool) -> float | None:
        """Scores the parameters on the validation split (each process on its own copy, the
        same numbers everywhere, so the same decisions) and logs the epoch; returns the
        ``best_metric`` (None where nothing was scored)."""
        tc, stage = self.cfg.train, stage_of_epoch(self.cfg, self.epoch - 1)
        rec = {"kind": "epoch", "step": self.step, "epoch": self.epoch, "stage": stage}
        if not (validate and self.ds.num_samples("val") > 0):
            if self.selection.select_last:  # so `cdstraj inspect` counts the epochs
                self.log.write(rec)
            return None
        params = self.state.eval_params
        if jax.process_count() > 1:
            params = distributed.local_copy(params)
        val = self.validate_fn(
            params,
            self.ds,
            self.cfg,
            "val",
            jax.random.fold_in(val_key, self.epoch),
            num_units=tc.val_num_units,
            max_batches=tc.val_max_batches,
        )
        rec.update({f"val_{k}": v for k, v in val.items()})
        self.log.write(rec)
        metric = rec.get(tc.best_metric)
        if metric is not None and not math.isfinite(metric):
            raise diverged(self.step, metric, None, self.ckpt, self.workdir, what="validation")
        return metric

    def run_epochs(self, stop_after: int | None) -> tuple[str, str | None]:
        """Trains the remaining epochs; returns ``(status, signal)``."""
        tc = self.cfg.train
        base_key = jax.random.key(tc.seed)
        # Step keys are fold_in(base_key, step); validation draws from a stream no step reaches.
        val_key = jax.random.fold_in(base_key, np.uint32(2**32 - 1))
        records = StepRecords(self.step)
        with Interrupt() as interrupt:
            while self.epoch < self.epochs:
                if self.epoch > 0 and stage_of_epoch(self.cfg, self.epoch) != stage_of_epoch(
                    self.cfg, self.epoch - 1
                ):
                    self.selection.new_stage()
                stopped = self.train_epoch(base_key, records, interrupt, stop_after)
                if stopped is not None:
                    return "interrupted", None if stopped == "steps" else stopped
                self.start_batch, self.epoch = 0, self.epoch + 1
                validate = self.epoch % tc.eval_every_epochs == 0 or self.epoch == self.epochs
                metric = self.validate(val_key, validate)
                if self.selection.epoch_end(
                    self.ckpt,
                    self.step,
                    self.state,
                    lambda: self.meta_at(self.epoch, 0),
                    validate=validate,
                    metric=metric,
                    last_epoch=self.epoch >= self.epochs,
                ):
                    return "early_stopped", None
        return "done", None
