"""What the recorded runs' configs differ in from what today's config file gives them.

A results block rendered after a config file moved on says which values to ``--set`` to
retrain its runs as they were (:func:`config_drift`, :func:`fmt_drift`).
"""

from __future__ import annotations

import json

from cdstraj_jax.experiments.plan import DATASETS, REPO, run_config

PER_RUN_KEYS = frozenset({"name", "train.seed", "train.init_from"})
"""Config keys each run sets for itself (its seed, the checkpoint it starts from), never drift."""

PRETRAIN_KEYS = frozenset({"train.mse_epochs", "train.nll_epochs", "train.early_stopping_patience"})
"""What :func:`~cdstraj_jax.experiments.plan.pretrain_config` sets from the command line:
part of the pre-training's recipe."""

MISSING = "<missing>"
"""A :func:`config_drift` value: the record has no such key (it predates it)."""


def dotted_get(d: dict, key: str) -> tuple[bool, object]:
    """``(present, value)`` of ``"section.leaf"`` in a nested config dict (``None`` if absent)."""
    for k in key.split("."):
        if not isinstance(d, dict) or k not in d:
            return False, None
        d = d[k]
    return True, d


def config_drift(name: str, res: dict) -> tuple[dict[str, dict[str, list[str]]], list[str]]:
    """Where the runs' recorded configs differ from what today's config file would give them.

    Each run's expected config is rebuilt from the data set's config file as it is now, with the
    run's own overrides (ablation letter, ``train.*``; for ``sumo-pretrain`` its epochs and no
    early stopping), so the result is what to ``--set`` to retrain the runs as they were: e.g.
    a block rendered after the config file moved on. Records whose config lacks a whole section
    (written by hand or by tests) are skipped; a record of an older config format is read as
    migrated (:func:`~cdstraj_jax.config.migrate`).

    Args:
        name: the data set (:data:`~cdstraj_jax.experiments.plan.DATASETS`).
        res: the records (:func:`~cdstraj_jax.experiments.scores.load_results`).

    Returns:
        ``({"dotted.key": {recorded value as JSON: [run, ...]}}, [every run compared])``; the
        value is :data:`MISSING` for a record without the key (it predates it).
    """
    from cdstraj_jax.config import config_diff, load_config, migrate, to_dict

    base = load_config(str(REPO / DATASETS[name][0]))
    sections = set(to_dict(base))
    drift: dict[str, dict[str, list[str]]] = {}
    compared = []
    for run, rec in sorted(res.items()):
        got = rec.get("config")
        if not isinstance(got, dict) or not sections <= set(got):
            continue
        got = migrate(got)  # an older record's keys hold what they meant
        compared.append(run)
        if run == "sumo-pretrain":
            want, skip = base, PER_RUN_KEYS | PRETRAIN_KEYS
        else:
            want, skip = run_config(base, rec.get("overrides", {})), PER_RUN_KEYS
        for key, (was, _now) in config_diff(got, to_dict(want)).items():
            if key in skip:
                continue
            value = json.dumps(was) if dotted_get(got, key)[0] else MISSING
            drift.setdefault(key, {}).setdefault(value, []).append(run)
    return drift, compared


def fmt_drift(name: str, drift: dict[str, dict[str, list[str]]], compared: list[str]) -> str:
    """One sentence on :func:`config_drift`: what the runs were trained with, against today."""
    from cdstraj_jax.config import load_config, to_dict

    cfg_path = DATASETS[name][0]
    if not drift:
        return (
            f"Every run here has today's `{cfg_path}` config, apart from its own seed, ablation, "
            "pre-training and refit (train + val)."
        )
    now = to_dict(load_config(str(REPO / cfg_path)))
    parts = []
    for key, by_value in sorted(drift.items()):
        cur = dotted_get(now, key)[1]
        was = []
        for value, runs in sorted(by_value.items()):
            text = f"no `{key}` (older record)" if value == MISSING else f"`{key}={value}`"
            if len(runs) < len(compared):
                text += f" ({', '.join(runs)})"
            was.append(text)
        parts.append(f"{' or '.join(was)}, now {json.dumps(cur)}")
    return (
        f"Against today's `{cfg_path}` these runs were trained with "
        + "; ".join(parts)
        + ". `--set` those values (and a fresh `--out`) to retrain them as they were."
    )
