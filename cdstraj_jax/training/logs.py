"""What a run writes as it trains: ``metrics.jsonl``, TensorBoard events and a progress bar.

Process 0 of a multi-process run writes them (:func:`open_log`, :func:`open_progress`); the
others get the silent :class:`NoLog` and no bar. Records are JSON lines of ``kind`` ``"step"``
(every ``train.log_every_steps``: the loss and its parts, the gradient norm, steps per second)
or ``"epoch"`` (a validation's ``val_*`` metrics), which :mod:`cdstraj_jax.training.summary`
reads back.
"""

from __future__ import annotations

import json
import time
from pathlib import Path


class MetricsLog:
    """Metrics to ``WORKDIR/metrics.jsonl`` and TensorBoard event files in ``WORKDIR/tb``."""

    def __init__(self, workdir: Path, *, tensorboard: bool = True):
        self.file = open(workdir / "metrics.jsonl", "a")  # noqa: SIM115 - closed in close()
        self.tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(workdir / "tb"))

    def write(self, record: dict):
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tb is not None:
            prefix = record.get("kind", "step")
            for k, v in record.items():
                if isinstance(v, int | float) and k not in ("step", "epoch"):
                    self.tb.add_scalar(f"{prefix}/{k}", v, record["step"])

    def close(self):
        self.file.close()
        if self.tb is not None:
            self.tb.close()


class NoLog:
    """The metrics log of the processes other than process 0 of a multi-process run."""

    def write(self, record: dict):
        pass

    def close(self):
        pass


def open_log(workdir: Path, *, tensorboard: bool, primary: bool) -> MetricsLog | NoLog:
    """The run's log: a :class:`MetricsLog` on process 0, a :class:`NoLog` elsewhere."""
    return MetricsLog(workdir, tensorboard=tensorboard) if primary else NoLog()


class StepRecords:
    """The ``"step"`` records: each with the steps per second since the previous one."""

    def __init__(self, step: int):
        self.t_last, self.n_last = time.perf_counter(), step
        self.rate = 0.0

    def record(self, step: int, epoch: int, stage: str, metrics: dict) -> dict:
        now = time.perf_counter()
        self.rate = (step - self.n_last) / max(now - self.t_last, 1e-9)
        self.t_last, self.n_last = now, step
        rec = {"kind": "step", "step": step, "epoch": epoch, "stage": stage}
        rec["steps_per_s"] = self.rate
        rec.update({k: float(v) for k, v in metrics.items() if k != "finite"})
        return rec


class Progress:
    """The progress bar of the steps (tqdm on stderr); the run's first step, which compiles
    the step of both stages, is shown as compiling and left out of the rate and the ETA."""

    def __init__(self, total: int, initial: int):
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=initial, desc="train", unit="step", dynamic_ncols=True)

    def compiling(self, stage: str) -> None:
        self.bar.set_description(f"compiling the train step ({stage} stage)")

    def compiled(self, stage: str) -> None:
        self.bar.unpause()
        self.bar.set_description(f"train ({stage})")

    def postfix(self, loss: float, stage: str, rate: float) -> None:
        self.bar.set_postfix(loss=f"{loss:.3f}", stage=stage, sps=f"{rate:.1f}")

    def update(self) -> None:
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


class NoProgress:
    """No progress bar (``progress=False``, or a process other than 0)."""

    def compiling(self, stage: str) -> None:
        pass

    def compiled(self, stage: str) -> None:
        pass

    def postfix(self, loss: float, stage: str, rate: float) -> None:
        pass

    def update(self) -> None:
        pass

    def close(self) -> None:
        pass


def open_progress(total: int, initial: int, *, show: bool) -> Progress | NoProgress:
    """A :class:`Progress` bar where ``show``, else a :class:`NoProgress`."""
    return Progress(total, initial) if show else NoProgress()
