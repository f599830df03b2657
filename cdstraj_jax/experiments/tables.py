"""The pieces of the results tables: cells, rows and the sentences on the gains.

:mod:`cdstraj_jax.experiments.render` puts them together into one data set's Markdown.
"""

from __future__ import annotations

import numpy as np

from cdstraj_jax.experiments.plan import ENSEMBLE_GROUPS, HORIZONS
from cdstraj_jax.experiments.scores import record_fingerprint
from cdstraj_jax.experiments.stats import bootstrap_gain, rmse

# Reported on the full NGSIM (the paper's Table 1); for scale only, not this data.
REPORTED = {
    "CS-LSTM (reported, full NGSIM)": (0.61, 1.27, 2.09, 3.10, 4.37),
    "CDSTraj (reported, full NGSIM)": (0.36, 0.86, 1.36, 2.02, 2.85),
}

COMPONENTS = (
    ("diffusion", "use_diffusion"),
    ("temporal LSTM", "use_temporal_encoder"),
    ("spatial attn", "use_spatial_encoder"),
    ("ST fusion", "use_st_fusion"),
    ("maneuver dec.", "use_maneuver_decoder"),
)

GROUPS = (
    ("sumo-s", "CDSTraj (this code), SUMO pre-trained then fine-tuned"),
    (
        "sumo-refit-s",
        "CDSTraj (this code), SUMO pre-trained then fine-tuned on train + val, last checkpoint",
    ),
    ("F-s", "CDSTraj (this code), trained from scratch"),
)
"""Runs reported as mean ± std over their seeds: (name prefix, row label)."""

HEADLINE = {"us101": "sumo-s", "urban": "F-s"}
"""Each data set's headline recipe (its row in bold), chosen on validation by the rules in
docs/results.md: on US-101 the SUMO pre-training (3-6 % at 5 s over three seeds); on the urban
scenes training from scratch, since the pre-training failed its rule there."""

PAIRED_HORIZONS = ("4s", "5s")
"""Where the ablation table pairs the full model with each ablation: the goal's horizon, and
4 s, whose 495 US-101 test windows (52 vehicles) judge far more finely than 5 s's 36."""


def fmt_row(result: dict) -> str:
    """``0.61 / 1.49 / ...``: a result's RMSE at each horizon, for a progress line."""
    r = result["rmse_m"]
    return " / ".join("–" if r[h] is None else f"{r[h]:.2f}" for h in HORIZONS)


def fmt_gain(h: dict | None) -> str:
    """``+24.3 % [+14.8, +33.3]`` from one horizon of
    :func:`~cdstraj_jax.experiments.stats.bootstrap_gain`."""
    if h is None or h["gain"] is None or h["gain_ci"] is None:
        return "–"
    lo, hi = h["gain_ci"]
    return f"{100 * h['gain']:+.1f} % [{100 * lo:+.1f}, {100 * hi:+.1f}]"


def cells(v) -> str:
    """Table cells of values ``[horizon]`` (``–`` where NaN)."""
    return " | ".join("–" if np.isnan(x) else f"{x:.2f}" for x in v)


def cells_pm(mean, std) -> str:
    """Table cells ``mean ± std`` per horizon (``–`` where there is no value)."""
    return " | ".join(
        "–" if np.isnan(a) else f"{a:.2f} ± {b:.2f}" for a, b in zip(mean, std, strict=True)
    )


def ablation_row(res: dict, names: tuple[str, ...], boot: dict | None, with_ci: bool) -> str:
    """One row of the ablation table: the runs' mean (± std over several seeds)."""
    mc = res[names[0]]["config"]["model"]
    marks = " | ".join("✓" if mc[k] else "–" for _, k in COMPONENTS)
    vals = np.array([rmse(res[n]) for n in names])
    nlls = np.array([res[n]["test"]["best"]["nll"] for n in names])
    train_s = np.mean([res[n]["train_s"] for n in names])
    if len(names) > 1:
        cols = cells_pm(vals.mean(0), vals.std(0))
        nll = f"{nlls.mean():.2f} ± {nlls.std():.2f}"
    else:
        cols, nll = cells(vals[0]), f"{nlls[0]:.2f}"
    row = f"| {names[0][0]} ({', '.join(names)}) | {marks} | {cols} | {nll} | {train_s:.0f} |"
    if with_ci:
        row += "".join(
            f" {fmt_gain(boot['horizons'][h]) if boot else '–'} |" for h in PAIRED_HORIZONS
        )
    return row


def gain_sentence(what: str, boot: dict) -> str:
    """``what`` (an open parenthesis naming the predictors), the bootstrap's level and
    clusters, and its gain with interval at every horizon
    (:func:`~cdstraj_jax.experiments.stats.bootstrap_gain`)."""
    pct = int(round(100 * boot["level"]))
    at5 = boot["horizons"]["5s"]
    return (
        f"{what}, {pct} % interval from {boot['resamples']} resamples of the "
        f"{boot['clusters']} test vehicles, {at5['clusters'] if at5 else 0} of them with a "
        "true position at 5 s): "
        + ", ".join(f"{h[:-1]} s {fmt_gain(boot['horizons'][h])}" for h in HORIZONS)
        + "."
    )


def plain_gain_sentence(what: str, m: np.ndarray, cv: dict) -> str:
    """``what`` and the gain of RMSEs ``m`` ``[horizon]`` (metres) over CV's, without
    intervals (no per-window errors)."""
    gain = 100 * (1 - m / rmse(cv))
    return (
        f"{what}: "
        + ", ".join(
            f"{h[:-1]} s {'–' if np.isnan(g) else f'{g:+.1f} %'}"
            for h, g in zip(HORIZONS, gain, strict=True)
        )
        + "."
    )


def ensemble_rows(
    res: dict, errors: dict, prefix: str, label: str, cv: dict | None
) -> tuple[list[str], list[str]]:
    """The table row of a seed group's ensemble (``--studies ensemble``) and its sentences:
    its gain over CV and over its members' mean, with intervals where the per-window errors
    exist. Nothing when the group has no ensemble record."""
    name = ENSEMBLE_GROUPS.get(prefix)
    ens = res.get(name)
    if ens is None:
        return [], []
    members = ens["members"]
    stale = [
        m
        for m in members
        if m not in res or record_fingerprint(res[m]) != ens["member_records"].get(m)
    ]
    seeds = ", ".join(m[len(prefix) :] for m in members)
    row_label = f"{label}, ensemble of the seeds (the mean of their points)"
    if stale:
        row_label += f" (stale: {', '.join(stale)} changed since it was scored; rerun)"
    nll, ens_m = ens["test"]["best"]["nll"], rmse(ens)
    rows = [
        f"| {row_label} | {cells(ens_m)} | {nll:.2f} | "
        f"{len(members)} (seeds {seeds}) as one predictor |"
    ]
    sentences = []
    what = f"{label}, ensemble of seeds {seeds}"
    boot_cv = bootstrap_gain(res, errors, [name], "cv") if cv else None
    if boot_cv is not None:
        sentences.append(gain_sentence(f"Gain over constant velocity ({what}", boot_cv))
    elif cv:
        sentences.append(plain_gain_sentence(f"Gain over constant velocity ({what})", ens_m, cv))
    boot_members = bootstrap_gain(res, errors, [name], members) if not stale else None
    if boot_members is not None:
        sentences.append(
            gain_sentence(f"Gain of the ensemble over its members' mean ({what}", boot_members)
        )
    return rows, sentences
