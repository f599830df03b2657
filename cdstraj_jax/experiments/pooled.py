"""The cross-validation folds pooled: one RMSE per horizon over every window, and its tables.

Each fold leaves a run's and the CV baseline's per-window errors on its held-out scenes
(:mod:`cdstraj_jax.experiments.folds`). Concatenated over the folds they cover every window
once, so the pooled RMSE at each horizon is that of all the windows, and the vehicle-clustered
bootstrap (:func:`cdstraj_jax.evaluation.significance.compare`, with the tables' settings
:data:`~cdstraj_jax.experiments.stats.BOOTSTRAP`) resamples the vehicles of every scene.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cdstraj_jax.experiments.folds import fold_root
from cdstraj_jax.experiments.plan import DATASETS, HORIZONS
from cdstraj_jax.experiments.render import block_start, markers
from cdstraj_jax.experiments.scores import errors_path, record_fingerprint
from cdstraj_jax.experiments.stats import BOOTSTRAP
from cdstraj_jax.experiments.tables import fmt_gain

TITLES = {"us101": "NGSIM US-101", "urban": "Urban NGSIM (Lankershim + Peachtree)"}


def fold_plan(root: Path) -> dict:
    """The ``folds.json`` of a fold folder: its scenes, folds and splits."""
    return json.loads((root / "folds.json").read_text())


def pooled_errors(root: Path, name: str):
    """``(PointErrors, sample_hz)``: ``name``'s per-window test errors of every fold, in fold
    order.

    Raises:
        InputError: a fold without the file (not scored yet, or its errors did not give its
            record's RMSE), or folds of different sample rates.
    """
    from cdstraj_jax.errors import InputError
    from cdstraj_jax.evaluation.significance import ERROR_FIELDS, PointErrors, load_errors

    parts, rates = [], set()
    for k in range(fold_plan(root)["folds"]):
        path = errors_path(root / f"fold{k}" / f"{name}.json")
        if not path.exists():
            raise InputError(path, f"fold {k}: no per-window errors of {name}; rerun to score it")
        errors, hz = load_errors(path)
        parts.append(errors)
        rates.add(hz)
    if len(rates) != 1:
        raise InputError(root, f"{name}: folds of different sample rates {sorted(rates)}")
    fields = {f: np.concatenate([getattr(e, f) for e in parts]) for f in ERROR_FIELDS}
    return PointErrors(**fields), rates.pop()


def fold_records(root: Path, name: str) -> list[dict]:
    """``name``'s record of every fold, in fold order."""
    k = fold_plan(root)["folds"]
    return [json.loads((root / f"fold{i}" / f"{name}.json").read_text()) for i in range(k)]


def pool_run(root: Path, name: str, meta: dict) -> dict:
    """Pools run ``name``'s folds against the CV baseline's; writes ``<root>/<name>.pooled.json``.

    Cached while every fold's record (the run's and the baseline's) is unchanged.

    Returns:
        The pooled record: ``name``, ``meta``, ``folds``, ``seed``, ``scenes``, ``windows``,
        ``vehicles``, ``by_fold`` (each fold's scenes, windows and both RMSEs), ``fold_records``
        (fingerprints) and ``pooled``: :func:`~cdstraj_jax.evaluation.significance.compare`'s
        result of the run (A) against constant velocity (B), whose every horizon holds both
        RMSEs with intervals, the gain with its interval, and the windows and vehicles
        (``clusters``) with a true position there.

    Raises:
        InputError: a fold not scored, or the two not scored on the same windows.
    """
    import jax

    from cdstraj_jax.evaluation.significance import clusters, compare

    plan = fold_plan(root)
    runs, cvs = fold_records(root, name), fold_records(root, "cv")
    fingerprints = {
        f"fold{k}/{n}": record_fingerprint(rec)
        for k, pair in enumerate(zip(runs, cvs, strict=True))
        for n, rec in zip((name, "cv"), pair, strict=True)
    }
    path = root / f"{name}.pooled.json"
    if path.exists():
        cached = json.loads(path.read_text())
        if cached.get("fold_records") == fingerprints:
            return cached
    model, hz = pooled_errors(root, name)
    cv, _ = pooled_errors(root, "cv")
    boot = compare(
        model,
        cv,
        jax.random.key(BOOTSTRAP["seed"]),
        sample_hz=hz,
        num_resamples=BOOTSTRAP["num_resamples"],
        level=BOOTSTRAP["level"],
    )
    by_fold = [
        {
            "fold": k,
            "test_scenes": len(split["test"]),
            "windows": run["test"]["best"]["samples"],
            "valid_points_by_horizon": run["test"]["best"]["valid_points_by_horizon"],
            "rmse_m": run["test"]["best"]["rmse_m"],
            "cv_rmse_m": cv_rec["test"]["best"]["rmse_m"],
            "checkpoint": run["test"]["best"].get("checkpoint"),
        }
        for k, (split, run, cv_rec) in enumerate(zip(plan["splits"], runs, cvs, strict=True))
    ]
    record = {
        "name": name,
        **meta,
        "folds": plan["folds"],
        "seed": plan["seed"],
        "scenes": len(plan["scenes"]),
        "windows": int(len(model.sq)),
        "vehicles": int(clusters(model).max()) + 1,
        "by_fold": by_fold,
        "fold_records": fingerprints,
        "train_s": sum(r.get("train_s", 0.0) for r in runs),
        "eval_s": sum(r.get("eval_s", 0.0) for r in runs),
        "pooled": boot,
    }
    path.write_text(json.dumps(record, indent=1, default=str))
    print(f"[{name}] {plan['folds']} folds pooled: {pooled_sentence(record)}", flush=True)
    return record


def load_pooled(root: Path) -> dict[str, dict]:
    """``{run: pooled record}`` of a fold folder (none where it does not exist)."""
    return {
        p.name.removesuffix(".pooled.json"): json.loads(p.read_text())
        for p in sorted(root.glob("*.pooled.json"))
    }


def fmt_rmse(value: float | None, ci: list | None) -> str:
    """``0.74 [0.70, 0.78]`` (``–`` without a value)."""
    if value is None:
        return "–"
    return f"{value:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")


def pooled_sentence(record: dict) -> str:
    """The pooled RMSE and gain over CV at each horizon, on one line (progress output)."""
    parts = []
    for h in HORIZONS:
        x = record["pooled"]["horizons"][h]
        if x is None:
            parts.append(f"{h[:-1]} s –")
            continue
        parts.append(f"{h[:-1]} s {x['rmse_a_m']:.2f} m ({fmt_gain(x)} over CV)")
    return ", ".join(parts)


def render_pooled(name: str, root: Path, records: dict[str, dict]) -> list[str]:
    """The Markdown of one data set's cross-validation: the pooled table, then each fold's."""
    plan = fold_plan(root)
    first = next(iter(records.values()))
    horizons = first["pooled"]["horizons"]
    sizes = [len(s["test"]) for s in plan["splits"]]
    vals = sorted({len(s["val"]) for s in plan["splits"]})
    level = int(round(100 * first["pooled"]["level"]))
    lines = [
        f"#### {TITLES.get(name, name)}: {plan['folds']}-fold cross-validation by scene",
        "",
        f"The {len(plan['scenes'])} scenes dealt into {plan['folds']} folds (seed "
        f"{plan['seed']}; {' / '.join(map(str, sizes))} scenes). Each fold's runs train on the "
        f"other folds' scenes less {' or '.join(map(str, vals))} scene{'s' * (vals != [1])} "
        "of inner validation, on which the checkpoint is chosen (and training stopped early), "
        "and are scored on the fold's own windows. "
        f"Pooled, that is {first['windows']:,} windows of {first['vehicles']} vehicles, each "
        "scored once, by a model that never trained or selected on its scene. RMSE in metres "
        "(the most probable maneuver's mode, best checkpoint) with its "
        f"{level} % interval from {first['pooled']['resamples']} resamples of vehicles; the "
        "gain over constant velocity is paired on the same vehicles (positive: better than "
        "CV).",
        "",
        "| | " + " | ".join(f"{h[:-1]} s" for h in HORIZONS) + " |",
        "|---|" + "---|" * len(HORIZONS),
        "| windows (vehicles) with a true position | "
        + " | ".join(
            "–"
            if horizons[h] is None
            else f"{horizons[h]['windows']:,} ({horizons[h]['clusters']})"
            for h in HORIZONS
        )
        + " |",
        "| constant velocity | "
        + " | ".join(
            "–"
            if horizons[h] is None
            else fmt_rmse(horizons[h]["rmse_b_m"], horizons[h]["rmse_b_ci_m"])
            for h in HORIZONS
        )
        + " |",
    ]
    for run, rec in records.items():
        hs = rec["pooled"]["horizons"]
        lines.append(
            f"| {run} | "
            + " | ".join(
                "–" if hs[h] is None else fmt_rmse(hs[h]["rmse_a_m"], hs[h]["rmse_a_ci_m"])
                for h in HORIZONS
            )
            + " |"
        )
    for run, rec in records.items():
        hs = rec["pooled"]["horizons"]
        lines.append(
            f"| {run}: gain over constant velocity | "
            + " | ".join(fmt_gain(hs[h]) for h in HORIZONS)
            + " |"
        )
    lines += [
        "",
        "Per fold (its test windows, those with a true position at 5 s, and the RMSE at 5 s, "
        "metres):",
        "",
        "| fold | test scenes | windows | at 5 s | constant velocity | "
        + " | ".join(records)
        + " |",
        "|---|---|---|---|---|" + "---|" * len(records),
    ]
    for k in range(plan["folds"]):
        f0 = first["by_fold"][k]
        cells = [
            "–"
            if r["by_fold"][k]["rmse_m"]["5s"] is None
            else f"{r['by_fold'][k]['rmse_m']['5s']:.2f}"
            for r in records.values()
        ]
        cv5 = f0["cv_rmse_m"]["5s"]
        lines.append(
            f"| {k} | {f0['test_scenes']} | {f0['windows']:,} | "
            f"{f0['valid_points_by_horizon']['5s']:,} | {'–' if cv5 is None else f'{cv5:.2f}'} | "
            + " | ".join(cells)
            + " |"
        )
    total = sum(r["train_s"] + r["eval_s"] for r in records.values())
    commits = sorted({r.get("commit", "unrecorded") for r in records.values()})
    machines = sorted({r.get("machine", "unrecorded machine") for r in records.values()})
    lines += [
        "",
        f"{len(records) * plan['folds']} trainings, {total / 60:.0f} min of training + "
        f"evaluation in all; pooled at commit(s) {', '.join(f'`{c}`' for c in commits)}; "
        f"{'; '.join(machines)}.",
        "",
    ]
    return lines


def render_folds(
    out: Path, argv: list[str], folds: int, seed: int = 0, block: str | None = None
) -> str:
    """The generated block of ``--folds``: every data set's pooled cross-validation under
    ``out``, between the ``reproduce_ngsim_folds`` markers (``--block NAME``: its own).
    """
    begin, end = markers(block or "folds")
    lines = block_start(begin, out, argv)
    found = False
    for name in DATASETS:
        root = fold_root(out / name, folds, seed)
        records = load_pooled(root)
        if records:
            found = True
            lines += render_pooled(name, root, records)
    if not found:
        lines += [f"No run cross-validated in {folds} folds (seed {seed}) under `{out}` yet.", ""]
    lines.append(end)
    return "\n".join(lines)
