"""The files a scored run leaves: its JSON record and its per-window test errors.

A record ``<out>/<dataset>/<name>.json`` holds a run's config and its test scores; beside it
``<name>.errors.npz`` holds its per-window squared errors
(:func:`cdstraj_jax.evaluation.significance.save_errors`), written only when they give the
record's RMSE, so the tables' intervals always stand for the tables' numbers.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from cdstraj_jax.experiments.plan import HORIZONS


def record_fingerprint(record: dict) -> str:
    """A short hash of a run's record: an ensemble is rescored when one of its members' changes
    (retrained, rescored)."""
    import hashlib

    text = json.dumps(record, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def errors_path(result_path: Path) -> Path:
    """Where a run's (or baseline's) per-window test errors sit beside its record."""
    return result_path.with_name(f"{result_path.stem}.errors.npz")


def rmse_mismatch(errors, sample_hz: float, best: dict) -> str | None:
    """Where per-window errors disagree with a record's RMSE (relative 1e-3), or ``None``.

    Args:
        errors: :class:`~cdstraj_jax.evaluation.significance.PointErrors` of the test split.
        sample_hz: the windows' sample rate, Hz.
        best: the record's ``test.best`` result (its ``rmse_m`` in metres).
    """
    from cdstraj_jax.evaluation.significance import rmse_by_horizon

    got = rmse_by_horizon(errors, sample_hz)
    for h in HORIZONS:
        want = best["rmse_m"][h]
        if (want is None) != (got[h] is None) or (
            want is not None and not np.isclose(got[h], want, rtol=1e-3)
        ):
            return f"per-window errors give RMSE {got[h]} m at {h}, the record {want} m"
    return None


def save_run_errors(
    predictor: str | Path | list[Path], samples: Path, path: Path, best: dict
) -> bool:
    """Writes the per-window test errors of a run's best checkpoint, or of a baseline, to
    ``path``, if they give the record's RMSE.

    They come from a second prediction pass with the key
    :func:`~cdstraj_jax.evaluation.evaluate.evaluate_run` used, so they must give the
    record's RMSE; otherwise nothing is written (with a warning), rather than put intervals
    around other numbers than the table's (e.g. a run scored by an older version, or on
    another CPU), and the table shows that run's plain gain.

    Args:
        predictor: a training workdir (its best checkpoint at the most probable mode), a
            list of them (an ensemble: the mean of those points), or a baseline's name
            (``cv``, ``ca``).
        samples: the sample directory whose test split is scored.
        path: the ``.errors.npz`` file to write.
        best: the record's ``test.best`` result.

    Returns:
        Whether the file was written.
    """
    from cdstraj_jax.data.dataset import SampleDataset
    from cdstraj_jax.evaluation.evaluate import predictor_errors
    from cdstraj_jax.evaluation.significance import save_errors

    ds = SampleDataset(samples)
    predictor = [str(p) for p in predictor] if isinstance(predictor, list) else str(predictor)
    errors = predictor_errors(predictor, ds, "test", which="best")
    hz = ds.data_config.sample_hz
    problem = rmse_mismatch(errors, hz, best)
    if problem:
        path.unlink(missing_ok=True)  # an older file would stand for the new record
        print(f"warning: {path}: not written: {problem}", file=sys.stderr, flush=True)
        return False
    save_errors(path, errors, hz)
    return True


def backfill_errors(predictor: str | Path | list[Path], samples: Path, result_path: Path) -> None:
    """Gives a record scored before the records had per-window errors (or whose errors were
    dropped) its ``.errors.npz``, from its recorded best result (:func:`save_run_errors`)."""
    if not errors_path(result_path).exists():
        best = json.loads(result_path.read_text())["test"]["best"]
        save_run_errors(predictor, samples, errors_path(result_path), best)


def load_results(out: Path) -> dict[str, dict]:
    """``{name: record}`` of every ``<name>.json`` in a data set's folder ``out``."""
    return {p.stem: json.loads(p.read_text()) for p in sorted(out.glob("*.json"))}


def load_all_errors(out: Path) -> dict[str, tuple]:
    """``{name: (PointErrors, sample_hz, path)}`` of every ``<name>.errors.npz`` in ``out``."""
    from cdstraj_jax.evaluation.significance import load_errors

    return {
        p.name.removesuffix(".errors.npz"): (*load_errors(p), p)
        for p in sorted(out.glob("*.errors.npz"))
    }
