"""A training run's validation history, read back from its ``metrics.jsonl``.

What ``cdstraj inspect WORKDIR`` prints: each epoch's validation RMSE (metres) and NLL
(nats), which epoch holds the best checkpoint, and whether the run trained all its planned
epochs. It answers "why is this run's best checkpoint from the MSE stage?" without
TensorBoard, and is how the validation numbers in ``docs/results.md`` are read off.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from cdstraj_jax.config import migrate
from cdstraj_jax.errors import InputError
from cdstraj_jax.evaluation.metrics import HORIZONS_S

METRICS = "metrics.jsonl"
HORIZONS = tuple(f"{s}s" for s in HORIZONS_S)  # the keys of the logged val_rmse_{h}_m


def is_run(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a training workdir (it holds ``config.json`` and a metrics log)."""
    p = Path(path)
    return (p / METRICS).is_file() and (p / "config.json").is_file()


def best_epoch(
    epochs: list[dict], best_metric: str = "val_rmse_mean_m", selection: str | None = None
) -> int | None:
    """Which of a run's epoch records holds the checkpoint it keeps as its best (an index into
    ``epochs``): the lowest ``best_metric`` (the first of equal values, as the checkpointer
    keeps the first new best), or under ``train.checkpoint_selection="last"`` the newest epoch
    record (every epoch's end logs one there, validated or not). ``None`` if none says."""
    if selection == "last":
        return len(epochs) - 1 if epochs else None
    scored = [i for i, r in enumerate(epochs) if r.get(best_metric) is not None]
    return min(scored, key=lambda i: epochs[i][best_metric]) if scored else None


def summarize_run(workdir: str | os.PathLike) -> dict:
    """The run's epochs, its best validation epoch and how it ended.

    Returns:
        ``{"path", "best_metric", "checkpoint_selection", "planned_epochs", "epochs_run",
        "stopped_early", "best": {"epoch", "stage", "step", "val_rmse_m": {"1s": ...},
        "val_rmse_mean_m", "val_nll"}, "epochs": [the same per epoch]}``; RMSE in metres, NLL
        in nats. Under ``train.checkpoint_selection="last"`` the best is the newest epoch
        (:func:`best_epoch`).

    Raises:
        InputError: no metrics log, or a line of it that is not JSON.
    """
    workdir = Path(workdir)
    path = workdir / METRICS
    if not path.is_file():
        raise InputError(workdir, f"not a training run (no {METRICS})")
    cfg = migrate(json.loads((workdir / "config.json").read_text()))
    train = cfg.get("train", {})
    metric = train.get("best_metric", "val_rmse_mean_m")
    epochs = []
    with path.open() as f:
        for i, line in enumerate(f, 1):
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                raise InputError(path, f"line {i}: not JSON") from None
            if rec.get("kind") == "epoch":
                epochs.append(rec)
    rows = [
        {
            "epoch": r["epoch"],
            "stage": r.get("stage"),
            "step": r.get("step"),
            "val_rmse_m": {h: r.get(f"val_rmse_{h}_m") for h in HORIZONS},
            "val_rmse_mean_m": r.get("val_rmse_mean_m"),
            "val_nll": r.get("val_nll"),
            metric: r.get(metric),
        }
        for r in epochs
    ]
    selection = train.get("checkpoint_selection", "val")
    i = best_epoch(epochs, metric, selection)
    best = None if i is None else rows[i]
    planned = int(train.get("mse_epochs", 0)) + int(train.get("nll_epochs", 0))
    run = rows[-1]["epoch"] if rows else 0
    return {
        "path": str(workdir),
        "best_metric": metric,
        "checkpoint_selection": selection,
        "planned_epochs": planned,
        "epochs_run": run,
        "stopped_early": 0 < run < planned,
        "best": best,
        "epochs": rows,
    }
