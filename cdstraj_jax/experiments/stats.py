"""The numbers behind the tables: seed means and paired, vehicle-clustered bootstraps.

The intervals are :func:`cdstraj_jax.evaluation.significance.compare`'s, over the per-window
errors each record leaves (:mod:`cdstraj_jax.experiments.scores`), with the settings of
:data:`BOOTSTRAP`.
"""

from __future__ import annotations

import numpy as np

from cdstraj_jax.experiments.plan import HORIZONS
from cdstraj_jax.experiments.scores import rmse_mismatch

BOOTSTRAP = {"num_resamples": 2000, "level": 0.95, "seed": 0}
"""The tables' intervals: as ``cdstraj compare``'s defaults."""


def bootstrap_gain(res: dict, errors: dict, a: list[str], b: str | list[str]) -> dict | None:
    """The paired, vehicle-clustered bootstrap of the mean of runs ``a`` against ``b``.

    Args:
        res: the records (:func:`~cdstraj_jax.experiments.scores.load_results`).
        errors: ``{name: (PointErrors, sample_hz, path)}``
            (:func:`~cdstraj_jax.experiments.scores.load_all_errors`).
        a: the runs averaged on side A (e.g. a model's seeds).
        b: the reference (e.g. ``cv``), or the runs averaged on side B (an ablation's seeds).

    Returns:
        :func:`cdstraj_jax.evaluation.significance.compare`'s result, or ``None`` when one of
        them has no per-window errors (e.g. it was scored by an older version of this script).

    Raises:
        InputError: an error file that does not give its record's RMSE, or error files of
            other windows than each other's (both name the files).
    """
    from cdstraj_jax.errors import InputError
    from cdstraj_jax.evaluation.significance import compare

    bs = [b] if isinstance(b, str) else list(b)
    names = [*a, *bs]
    if not a or not bs or any(n not in errors for n in names):
        return None
    for n in names:
        problem = rmse_mismatch(*errors[n][:2], res[n]["test"]["best"]) if n in res else None
        if problem:
            raise InputError(errors[n][2], f"{problem} ({n}.json); rescore, or remove the file")
    import jax

    try:
        return compare(
            [errors[n][0] for n in a],
            [errors[n][0] for n in bs],
            jax.random.key(BOOTSTRAP["seed"]),
            sample_hz=errors[bs[0]][1],
            num_resamples=BOOTSTRAP["num_resamples"],
            level=BOOTSTRAP["level"],
        )
    except InputError as e:
        files = ", ".join(str(errors[n][2]) for n in names)
        raise InputError(None, f"{files}: {e.message}") from e


def rmse(rec: dict, which: str = "best") -> np.ndarray:
    """A record's test RMSE ``[horizon]``, metres (NaN where no window has a true position).

    Args:
        rec: a run's record.
        which: its scored checkpoint or point: ``best``, ``last``, ``best_mean``.
    """
    r = rec["test"][which]["rmse_m"]
    return np.array([np.nan if r[h] is None else r[h] for h in HORIZONS])


def seed_stats(res: dict, prefix: str, key) -> tuple[np.ndarray, np.ndarray, list]:
    """The mean and population std over a seed group's records of ``key(record)``.

    Args:
        res: the records (:func:`~cdstraj_jax.experiments.scores.load_results`).
        prefix: the group's name prefix (``F-s``): its runs are ``<prefix><seed>``.
        key: what to average, from a record (e.g. :func:`rmse`).

    Returns:
        ``(mean, std, sorted seeds)``.
    """
    recs = [r for n, r in res.items() if n.startswith(prefix) and n[len(prefix) :].isdigit()]
    vals = np.array([key(r) for r in recs])
    return vals.mean(0), vals.std(0), sorted(r["config"]["train"]["seed"] for r in recs)


def ablation_rows(
    res: dict, errors: dict, ab: list[str]
) -> tuple[list[tuple[str, ...]], dict[tuple[str, ...], dict | None]]:
    """The ablation table's rows, each a tuple of runs (one ablation's seeds, or the full
    model's at a set of seeds the ablations were run at), and each ablation row's paired
    bootstrap: the full model at the same seeds against it (``None``: no interval)."""
    letters = sorted({n[0] for n in ab})
    groups = [
        tuple(sorted((n for n in ab if n[0] == m), key=lambda n: int(n[3:]))) for m in letters
    ]
    full_sets, paired = [], {}
    for g in groups:
        full = tuple(f"F-s{n[3:]}" for n in g)
        have = all(f in res for f in full)
        if have and full not in full_sets:
            full_sets.append(full)
        paired[g] = bootstrap_gain(res, errors, list(full), list(g)) if have else None
    if not full_sets and "F-s0" in res:
        full_sets = [("F-s0",)]
    full_sets.sort(key=len)
    return groups + full_sets, paired
