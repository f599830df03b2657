"""The results Markdown: each data set's tables, and their block in a document.

The tables go between ``<!-- reproduce_ngsim:begin -->`` and ``<!-- reproduce_ngsim:end -->``
of the document (``--write``), or between ``reproduce_ngsim_NAME`` markers (``--block NAME``),
so that each script and study owns its own block (:func:`write_doc`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cdstraj_jax.experiments.drift import config_drift, fmt_drift
from cdstraj_jax.experiments.plan import ABLATION_LETTERS, DATASETS, HORIZONS
from cdstraj_jax.experiments.scores import load_all_errors, load_results
from cdstraj_jax.experiments.stats import (
    BOOTSTRAP,
    ablation_rows,
    bootstrap_gain,
    rmse,
    seed_stats,
)
from cdstraj_jax.experiments.tables import (
    COMPONENTS,
    GROUPS,
    HEADLINE,
    PAIRED_HORIZONS,
    REPORTED,
    ablation_row,
    cells,
    cells_pm,
    ensemble_rows,
    gain_sentence,
    plain_gain_sentence,
)

BEGIN, END = "<!-- reproduce_ngsim:begin -->", "<!-- reproduce_ngsim:end -->"


def render_dataset(name: str, res: dict, level: int = 3, errors: dict | None = None) -> list[str]:
    """The Markdown of one data set's tables; its heading at ``level`` (``###``).

    Args:
        errors: ``{run name: (PointErrors, sample_hz, path)}``
            (:func:`~cdstraj_jax.experiments.scores.load_all_errors`); the gains over CV and
            the ablations' comparison get bootstrap intervals where they exist.
    """
    errors = errors or {}
    hashes = "#" * level
    if not res:
        return [f"{hashes} {name}: not run yet", ""]
    cv = res.get("cv")
    lines = []
    sizes = cv["test"]["best"] if cv else None
    title = {"us101": "NGSIM US-101", "urban": "Urban NGSIM (Lankershim + Peachtree)"}[name]
    lines += [f"{hashes} {title}", ""]
    if sizes:
        counts = " / ".join(str(sizes["valid_points_by_horizon"][h]) for h in HORIZONS)
        lines += [
            f"Test split: {sizes['samples']} windows; {counts} have a true position at "
            "1 / 2 / 3 / 4 / 5 s. RMSE in metres, CS-LSTM protocol (the mean of the most "
            "probable maneuver's mode), best checkpoint on validation"
            + (
                " (the train + val rows: the last checkpoint, trained on the training and "
                "validation scenes with the recipe chosen on validation)"
                if any(n.startswith("sumo-refit-") for n in res)
                else ""
            )
            + ".",
            "",
        ]
    runs = {
        n: tuple(f"--set {a}" for a in r.get("sets") or ())
        + tuple(f"--finetune-set {a}" for a in r.get("finetune_sets") or ())
        for n, r in sorted(res.items())
        if n not in ("cv", "ca") and "members" not in r  # an ensemble trains nothing
    }
    distinct = set(runs.values())
    if len(distinct) == 1 and distinct != {()}:
        lines += [
            "Every run here was trained by an invocation with "
            + ", ".join(f"`{a}`" for a in distinct.pop())
            + ".",
            "",
        ]
    elif len(distinct) > 1:  # runs made by invocations with different --set share this --out
        per_run = "; ".join(
            f"{n}: " + (", ".join(f"`{a}`" for a in sets) if sets else "none")
            for n, sets in runs.items()
        )
        lines += [f"The invocations' overrides by run: {per_run}.", ""]
    drift, compared = config_drift(name, res)
    if compared:
        lines += [fmt_drift(name, drift, compared), ""]
    pre = res.get("sumo-pretrain")
    if pre and pre.get("data", "bundled SUMO") != "bundled SUMO":
        lines += [
            f"SUMO pre-training data: `{pre['data']}`, windows with a `t0` every "
            f"{pre['data_t0_stride']} frames, {pre['data_train_windows']} training windows.",
            "",
        ]
    lines += [
        "| model | 1 s | 2 s | 3 s | 4 s | 5 s | NLL (nats) | runs |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for b, label in (("cv", "constant velocity"), ("ca", "constant acceleration")):
        if b in res:
            lines.append(f"| {label} | {cells(rmse(res[b]))} | – | – |")
    for label, v in REPORTED.items():
        lines.append(f"| *{label}* | {cells(np.array(v))} | – | – |")
    gains = []
    for prefix, label in GROUPS:
        if HEADLINE.get(name) == prefix:
            label = f"**{label}**"
        names = [n for n in res if n.startswith(prefix) and n[len(prefix) :].isdigit()]
        group = [res[n] for n in names]
        if not group:
            continue
        points = [("best", label, "")]
        if all("best_mean" in r["test"] for r in group):
            points.append(
                ("best_mean", f"{label.strip('*')}, mixture-mean point", ", mixture mean")
            )
        for which, row_label, tag in points:
            m, s, seeds = seed_stats(res, prefix, lambda r, w=which: rmse(r, w))
            nll_m, nll_s, _ = seed_stats(res, prefix, lambda r: r["test"]["best"]["nll"])
            if len(seeds) > 1:
                row = cells_pm(m, s)
                nll = f"{nll_m:.2f} ± {nll_s:.2f}"
            else:
                row, nll = cells(m), f"{nll_m:.2f}"
            lines.append(
                f"| {row_label} | {row} | {nll} | "
                f"{len(seeds)} (seed{'s' * (len(seeds) > 1)} {', '.join(map(str, seeds))}) |"
            )
            if not cv:
                continue
            boot = bootstrap_gain(res, errors, names, "cv") if which == "best" else None
            if boot is not None:
                what = f"Gain over constant velocity ({label.strip('*')}, mean over seeds"
                gains.append(gain_sentence(what, boot))
                continue
            what = f"Gain over constant velocity ({label.strip('*')}, mean over seeds{tag})"
            gains.append(plain_gain_sentence(what, m, cv))
        ens_lines, ens_gains = ensemble_rows(res, errors, prefix, label.strip("*"), cv)
        lines += ens_lines
        gains += ens_gains
    for g in gains:
        lines += ["", g]
    lines.append("")
    ab = [
        n for n in sorted(res) if n[:1] in ABLATION_LETTERS and n[1:3] == "-s" and n[3:].isdigit()
    ]
    if ab or any(n.startswith("F-s") for n in res):
        lines += [
            "Ablations (the paper's Table; one seed each unless stated; ✓ = component present):",
            "",
            "| model | "
            + " | ".join(c for c, _ in COMPONENTS)
            + " | 1 s | 2 s | 3 s | 4 s | 5 s | NLL | train (s) |",
            "|---|" + "---|" * (len(COMPONENTS) + 7),
        ]
        rows, paired = ablation_rows(res, errors, ab)
        with_ci = any(v is not None for v in paired.values())
        if with_ci:
            lines[-2] += "".join(f" full model's gain at {h[:-1]} s |" for h in PAIRED_HORIZONS)
            lines[-1] += "---|" * len(PAIRED_HORIZONS)
        for names in rows:
            lines.append(ablation_row(res, names, paired.get(names) if with_ci else None, with_ci))
        multi = any(len(names) > 1 for names in rows)
        if with_ci:
            lines += [
                "",
                "The last columns are the full model's gain over the ablation at "
                + " and ".join(h[:-1] for h in PAIRED_HORIZONS)
                + " s, paired on the same "
                "test vehicles and seeds (the full model at seed k against the ablation at "
                "seed k), "
                f"{int(round(100 * BOOTSTRAP['level']))} % interval from "
                f"{BOOTSTRAP['num_resamples']} resamples of vehicles (positive: the full model "
                "is better). "
                + (
                    "A row of several seeds shows their mean ± std, and its gain pairs the "
                    "mean of the full model's runs at those seeds with the mean of the "
                    "ablation's, in every resample; a one-seed row's interval does not hold "
                    "the seeds' spread."
                    if multi
                    else "One seed each, so the seeds' spread is not in it."
                ),
            ]
        lines.append("")
    extra = [n for n in ("nomirror-s0", "sumo-pretrain", "sumo-s0") if n in res]
    if extra or any(n.startswith("F-s") for n in res):
        lines += [
            "Training recipe (seed 0; the full model's last checkpoint shows what early "
            "stopping / best-checkpoint selection on validation buys):",
            "",
            "| variant | 1 s | 2 s | 3 s | 4 s | 5 s | NLL | train (s) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        labels = {
            "F-s0": "full recipe (mirroring, best checkpoint)",
            "nomirror-s0": "without mirroring",
            "sumo-pretrain": "SUMO pre-training only (never sees this data)",
            "sumo-s0": "SUMO pre-training, then fine-tuning",
        }
        for n in ["F-s0", *extra]:
            if n not in res:
                continue
            r = res[n]
            nll = r["test"]["best"]["nll"]
            lines.append(f"| {labels[n]} | {cells(rmse(r))} | {nll:.2f} | {r['train_s']:.0f} |")
            if n == "F-s0":
                r_last = r["test"]["last"]
                lines.append(
                    f"| full recipe, last checkpoint (step {r_last['checkpoint']['step']}) | "
                    f"{cells(rmse(r, 'last'))} | {r_last['nll']:.2f} | – |"
                )
        lines.append("")
    runs = [r for n, r in res.items() if "train_s" in r]
    scored = [r for r in res.values() if "members" in r]  # ensembles: evaluation only
    if runs:
        total = sum(r["train_s"] + r.get("eval_s", 0) for r in runs)
        total += sum(r.get("eval_s", 0) for r in scored)
        commits = sorted({r["commit"] for r in runs + scored})
        machines = sorted({r["machine"] for r in runs + scored})
        also = f" and {len(scored)} ensemble{'s' * (len(scored) > 1)} scored" if scored else ""
        lines += [
            f"{len(runs)} trainings{also}, {total / 60:.0f} min of training + evaluation in all; "
            f"commit(s) {', '.join(f'`{c}`' for c in commits)}; "
            f"{'; '.join(machines)}.",
            "",
        ]
        copied = {}
        for n, r in sorted(res.items()):
            if r.get("copied_from"):
                copied.setdefault(r["copied_from"], []).append(n)
        for src, names in copied.items():
            lines += [
                f"{', '.join(names)}: trained under `{src}` by an invocation with the same "
                "config, and copied here (with the path of the checkpoint they start from).",
                "",
            ]
    return lines


def markers(block: str | None) -> tuple[str, str]:
    """The begin/end markers of the generated block (``--block NAME`` gets its own)."""
    if not block:
        return BEGIN, END
    if not block.replace("_", "").replace("-", "").isalnum():
        raise ValueError(f"--block {block}: letters, digits, '-' and '_' only")
    return f"<!-- reproduce_ngsim_{block}:begin -->", f"<!-- reproduce_ngsim_{block}:end -->"


def block_start(begin: str, out: Path, argv: list[str]) -> list[str]:
    """A generated block's first lines: its marker and where and how it was generated."""
    return [
        begin,
        "",
        "Generated by `python benchmarks/reproduce_ngsim.py` from the cached runs under "
        f"`{out}` (last invocation: `{' '.join(argv) or '(defaults)'}`); edit the script, not "
        "these tables.",
        "",
    ]


def render(out: Path, argv: list[str], block: str | None = None) -> str:
    """The generated block: every data set's tables from the records under ``out``.

    Args:
        out: ``--out``; each data set's records are in ``out/<dataset>``.
        argv: the invocation's arguments, quoted in the block.
        block: ``--block``: only the data sets that have records, one heading level down.
    """
    begin, end = markers(block)
    lines = block_start(begin, out, argv)
    for name in DATASETS:
        res = load_results(out / name)
        if res or not block:
            # a named block sits under its own section heading in the document
            lines += render_dataset(
                name, res, level=4 if block else 3, errors=load_all_errors(out / name)
            )
    lines.append(end)
    return "\n".join(lines)


def write_doc(path: Path, text: str) -> None:
    """Replaces the generated block of ``path`` whose markers ``text`` starts and ends with.

    ``text`` is ``<!-- NAME:begin -->`` … ``<!-- NAME:end -->``; each script owns one NAME,
    so the reproduce tables and the schedule study never overwrite each other. Without that
    block in ``path``, ``text`` is appended.
    """
    from cdstraj_jax.io import atomic_path

    lines = text.strip().splitlines()
    begin, end = lines[0], lines[-1]
    if not (begin.endswith(":begin -->") and end.endswith(":end -->")):
        raise ValueError("generated text must start and end with its begin/end markers")
    doc = path.read_text() if path.exists() else "# Results\n\n"
    if begin in doc and end in doc:
        head, rest = doc.split(begin, 1)
        doc = head + text + rest.split(end, 1)[1]
    else:
        doc = doc.rstrip() + "\n\n" + text + "\n"
    with atomic_path(path) as tmp:
        Path(tmp).write_text(doc)
