"""The schedule study: accuracy against wall time for noise schedules × reverse samplers.

Usage:
    python benchmarks/schedules.py [--out runs/reproduce/us101] [--base sumo-s0]
        [--schedules linear cosine sigmoid] [--samplers ddpm:100 ddim:50 ddim:20 ddim:10 ddim:5]
        [--finetune-epochs 1] [--plugin my_schedules.py] [--write docs/results.md]
        [--plot docs/figures/schedules.png]
    python benchmarks/schedules.py --protocol scratch [--scratch-out runs/sched-train]
        [--base sumo-s0] [--schedules ...] [--samplers ...] [--set KEY=VALUE ...]

Protocol ``finetune`` (the default). The denoiser ``ε_θ(x, δ, C)`` is conditioned on the step
index, so a model trained under one β schedule cannot simply be sampled under another. Each
schedule's model is therefore the trained full model (``<out>/runs/<base>``, from
``benchmarks/reproduce_ngsim.py``) fine-tuned for ``--finetune-epochs`` NLL epochs under that
schedule (``train.init_from``; the linear schedule gets the same fine-tuning, so every row has
the same training budget). Each fine-tuned model is then scored with every sampler on the test
windows that have a true position at 5 s (the only windows RMSE at 5 s counts, which keeps
DDPM-100 affordable on 2 cores): RMSE at 5 s of the target, minADE/minFDE of the diffusion's
neighbour futures (K units), and the wall time per 1,000 windows (after one compiled warm-up
batch). Every model samples with ``x̂_0`` clipped to ``±--clip-x0`` (``diffusion.clip_x0``,
default 5 units = 25 m of residual): the cosine schedule's ``ᾱ_Γ ≈ 2.4·10⁻⁷`` amplifies any
error of ``ε̂`` at the noisiest step by ~2,000×, and unclipped it sends units thousands of
metres away (``--clip-x0 none`` shows it).

Protocol ``scratch``. Each schedule's model is the ``--base`` recipe of
``benchmarks/reproduce_ngsim.py`` (``sumo-s0``: the SUMO pre-training and the US-101
fine-tuning at seed 0; ``F-s0``: from scratch) trained under that schedule from its first step,
``diffusion.schedule`` and ``diffusion.clip_x0`` set for both stages (``reproduce_ngsim.py
--out <scratch-out>/<schedule> --only <base> --set diffusion.schedule=<schedule> --set
diffusion.clip_x0=<clip>``, which this script runs, or finds cached). No schedule inherits a
denoiser trained under another, so no row is handicapped by the conversion, and each costs a
whole training (for ``sumo-s0``, 62–71 min with three of them sharing 2 cores:
docs/results.md). Besides the sampler rows (the best checkpoint on the 5 s windows, as above),
it reports each model's whole test split at 1–5 s with the config's own sampler, and its paired
gain over the first schedule's model at 4 and 5 s (vehicle-clustered bootstrap, as the results
tables). Scored rows are cached in ``<scratch-out>/<base>-clip<clip>.jsonl`` with the
fingerprint of the run they scored; a row of a run retrained since is scored again.

Adding a schedule or a sampler: write a Python file that registers the schedule with
:func:`cdstraj_jax.diffusion.register_beta_schedule` and defines the sampler as a module
attribute: a class (or function) that ``NAME(steps=S, spacing=SP)`` makes a sampler value of,
following the protocol of :mod:`cdstraj_jax.diffusion.samplers` (``stochastic``,
``timesteps``, ``coefficients``, ``update``; ``diffusion.DDIM`` is one such class). Pass the
file with ``--plugin``, the schedule's name with ``--schedules`` and the attribute's name with
``--samplers NAME:steps[:spacing]``, and rerun this command. For example, with
``--plugin my_samplers.py --samplers ddim_half:10`` and ``my_samplers.py``::

    from cdstraj_jax import diffusion


    def ddim_half(steps, spacing):  # DDIM half-way to DDPM's noise
        return diffusion.DDIM(steps=steps, eta=0.5, spacing=spacing)

(a sampler of one's own is a small frozen class, as ``AddT`` in
``tests/test_diffusion_sampling.py``). A built-in name (``ddpm``, ``ddpm_beta``, ``ddim``:
``diffusion.sampler_from_name``) samples with the scored run's ``diffusion.eta`` (DDIM).

Caching. Each study's fine-tunes and scored rows live in ``<out>/schedules/<study>/``, where
``<study>`` names the base run and the fine-tuning settings (``sumo-s0-ft1-lr0.0003-clip5.0``),
so changing ``--base``, ``--finetune-epochs``, ``--finetune-lr`` or ``--clip-x0`` starts a new
study instead of reusing another one's models. Each fine-tune records a fingerprint of the base
run it started from (its config and best checkpoint step); if the base has been retrained since,
the study is refused (exit status 2) rather than mixing models.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np

from cdstraj_jax import provenance

REPO = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- schedules:begin -->", "<!-- schedules:end -->"
SCRATCH_BEGIN, SCRATCH_END = "<!-- schedules_scratch:begin -->", "<!-- schedules_scratch:end -->"
SCRATCH_DATASET = "us101"
DDIM_STEPS = (50, 20, 10, 5)
"""The DDIM step counts of the default ``--samplers``."""


class FullFutureSplit:
    """The windows of one split that have a true position at the last future frame."""

    def __init__(self, ds, split: str):
        arrays = ds.load(split)
        keep = arrays["fut_mask"][:, -1].astype(bool)
        self.arrays = {k: v[keep] for k, v in arrays.items()}
        self.num = int(keep.sum())

    def batches(self, split, batch_size, *, shuffle=False, pad=True, **_):
        del split, shuffle
        for i in range(0, self.num, batch_size):
            batch = {k: v[i : i + batch_size] for k, v in self.arrays.items()}
            n = len(batch["fut"])
            batch["sample_mask"] = np.arange(batch_size if pad else n) < n
            if pad and n < batch_size:
                batch = {
                    k: (
                        v
                        if k == "sample_mask"
                        else np.concatenate([v, np.zeros((batch_size - n, *v.shape[1:]), v.dtype)])
                    )
                    for k, v in batch.items()
                }
            yield batch


def study_dir(out: Path, base: str, epochs: int, lr: float, clip: float | None) -> Path:
    """``<out>/schedules/<study>``: one cache per base run and fine-tuning settings."""
    return out / "schedules" / f"{base}-ft{epochs}-lr{lr:g}-clip{clip}"


def base_fingerprint(base_dir: Path) -> str:
    """What identifies the base run a fine-tune starts from: its config and best checkpoint.

    Raises:
        InputError: ``base_dir`` is not a trained run (no ``config.json`` or best checkpoint).
    """
    from cdstraj_jax.errors import InputError

    config, best = base_dir / "config.json", base_dir / "checkpoints" / "best"
    if not config.exists() or not best.is_dir():
        raise InputError(base_dir, "--base: not a trained run (no config.json or best checkpoint)")
    steps = sorted(p.name for p in best.iterdir() if p.name.isdigit())
    h = hashlib.sha256(config.read_bytes())
    h.update(",".join(steps).encode())
    return h.hexdigest()[:16]


def finetune(
    out: Path, base: str, schedule: str, epochs: int, lr: float, clip: float | None
) -> Path:
    """``<study>/<schedule>``: the base run fine-tuned under ``schedule`` (cached).

    Raises:
        InputError: the cached fine-tune started from another version of the base run.
    """
    from cdstraj_jax.config import from_dict, override
    from cdstraj_jax.errors import InputError
    from cdstraj_jax.training.loop import train

    base_dir = out / "runs" / base
    workdir = study_dir(out, base, epochs, lr, clip) / schedule
    fingerprint = base_fingerprint(base_dir)
    done = workdir / "done.json"
    if done.exists():
        was = json.loads(done.read_text()).get("base_fingerprint")
        if was != fingerprint:
            raise InputError(
                done,
                f"base_fingerprint: fine-tuned from another {base} ({was}, now {fingerprint}); "
                "remove this directory to rerun the study",
            )
        return workdir
    cfg = from_dict(json.loads((base_dir / "config.json").read_text()))
    cfg = override(
        cfg,
        [
            f"diffusion.schedule={schedule}",
            f"diffusion.clip_x0={'null' if clip is None else clip}",
            f"train.init_from={base_dir}",
            "train.mse_epochs=0",
            f"train.nll_epochs={epochs}",
            f"train.learning_rate={lr}",
            "train.warmup_steps=20",
            "train.early_stopping_patience=null",
        ],
    )
    summary = train(
        cfg,
        str(workdir),
        str(out / "samples"),
        resume=(workdir / "checkpoints").exists(),
        progress=False,
    )
    if summary["status"] != "done":
        sys.exit(f"fine-tuning {schedule}: {summary['status']}; rerun to resume")
    done.write_text(
        json.dumps(
            {
                "train_s": summary["train_s"],  # over every session of a resumed run
                "summary": summary,
                "base": base,
                "base_fingerprint": fingerprint,
            },
            default=str,
        )
    )
    return workdir


def score(cfg, params, data: FullFutureSplit, sampler, seed: int) -> dict:
    """One sampler's metrics and wall time for a model's ``(cfg, params)``, under its own
    schedule (``diffusion.schedule``) and ``diffusion.num_units`` units."""
    import jax

    from cdstraj_jax.evaluation.evaluate import evaluate_params

    kw = dict(sampler=sampler, batch_size=cfg.train.eval_batch_size)
    key = jax.random.key(seed)
    evaluate_params(params, data, cfg, "test", key, max_batches=1, **kw)  # compile
    t0 = time.perf_counter()
    r = evaluate_params(params, data, cfg, "test", key, **kw)
    seconds = time.perf_counter() - t0
    return {
        "rmse_5s_m": r["rmse_5s_m"],
        "nbr_min_ade_m": r.get("nbr_min_ade_m"),
        "nbr_min_fde_m": r.get("nbr_min_fde_m"),
        "seconds": seconds,
        "s_per_1000": 1000 * seconds / data.num,
        "num_units": cfg.diffusion.num_units,
    }


def sampler_table(rows: list[dict]) -> list[str]:
    """The table of scored sampler rows, one line per row (both protocols)."""
    lines = [
        "| schedule | sampler | steps | RMSE 5 s (m) | nbr minADE (m) | nbr minFDE (m) "
        "| s / 1000 windows |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['schedule']} | {sampler_label(r)} | {r['steps']} | {r['rmse_5s_m']:.2f} | "
            f"{r['nbr_min_ade_m']:.2f} | {r['nbr_min_fde_m']:.2f} | {r['s_per_1000']:.1f} |"
        )
    return lines


def figure_link(plot: str | None, alt: str) -> list[str]:
    """The Markdown image of ``plot``, relative to ``docs/`` where it lies there."""
    if not plot:
        return []
    path = Path(plot).resolve()
    docs = REPO / "docs"
    rel = path.relative_to(docs).as_posix() if path.is_relative_to(docs) else str(path)
    return ["", f"![{alt}]({rel})"]


def render(rows: list[dict], meta: dict, argv: list[str], plot: str | None) -> str:
    lines = [
        BEGIN,
        "",
        f"Written by `python benchmarks/schedules.py {' '.join(argv)}` (generated). "
        f"{meta['windows']} test windows with a true 5 s position; K = {rows[0]['num_units']} "
        f"units; each schedule's model is `{meta['base']}` fine-tuned {meta['epochs']} "
        f"epoch{'' if meta['epochs'] == 1 else 's'} "
        f"under it, x̂₀ clipped to ±{meta['clip']} diffusion units (`diffusion.clip_x0`); "
        f"scored at commit `{meta['commit']}`, {meta['machine']}.",
        "",
        *sampler_table(rows),
        *figure_link(plot, "schedule study"),
        "",
        END,
    ]
    return "\n".join(lines)


def plot_rows(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    # one line per schedule and timestep spacing: a colour per schedule, a dash per spacing
    colours = {s: f"C{i}" for i, s in enumerate(dict.fromkeys(r["schedule"] for r in rows))}
    dashes = {"trailing": "-", "leading": "--", "linspace": ":"}
    for series in dict.fromkeys((r["schedule"], spacing_of(r)) for r in rows):
        rs = sorted(
            (r for r in rows if (r["schedule"], spacing_of(r)) == series),
            key=lambda r: r["s_per_1000"],
        )
        x = [r["s_per_1000"] for r in rs]
        label = series[0] if series[1] == "trailing" else f"{series[0]}, {series[1]}"
        style = dict(color=colours[series[0]], linestyle=dashes.get(series[1], "-."))
        for ax, key in zip(axes, ("rmse_5s_m", "nbr_min_fde_m"), strict=True):
            ax.plot(x, [r[key] for r in rs], marker="o", label=label, **style)
            for r in rs:
                ax.annotate(f"{r['method']}{r['steps']}", (r["s_per_1000"], r[key]), fontsize=7)
    axes[0].set_ylabel("target RMSE at 5 s (m)")
    axes[1].set_ylabel("neighbour minFDE (m)")
    for ax in axes:
        ax.set_xlabel("wall time per 1,000 windows (s)")
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.grid(alpha=0.3)
        ax.legend()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def spacing_of(row: dict) -> str:
    """A scored row's timestep spacing (rows from before the spacing was recorded: trailing)."""
    return row.get("spacing", "trailing")


def sampler_label(row: dict) -> str:
    """The table's sampler cell: ``ddim``, or ``ddim, leading`` off the default spacing."""
    sp = spacing_of(row)
    return row["method"] if sp == "trailing" else f"{row['method']}, {sp}"


def sampler_spec(spec: str) -> tuple[str, int, str]:
    """``"ddim:20"`` -> ``("ddim", 20, "trailing")``, ``"ddim:10:leading"`` ->
    ``("ddim", 10, "leading")``: a ``--samplers`` entry, checked once, at parsing."""
    from cdstraj_jax.diffusion import TIMESTEP_SPACINGS

    parts = spec.split(":")
    method, steps = parts[0], parts[1] if len(parts) > 1 else ""
    spacing = parts[2] if len(parts) == 3 else "trailing"
    if not method or not steps.isdigit() or int(steps) < 1 or len(parts) > 3:
        raise argparse.ArgumentTypeError(
            f"{spec}: expected name:steps[:spacing], e.g. ddim:20 or ddim:10:leading"
        )
    if spacing not in TIMESTEP_SPACINGS:
        raise argparse.ArgumentTypeError(
            f"{spec}: spacing {spacing!r} is not one of {', '.join(TIMESTEP_SPACINGS)}"
        )
    return method, int(steps), spacing


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/reproduce/us101")
    p.add_argument(
        "--base", default="sumo-s0", help="the run under <out>/runs to fine-tune (the headline's)"
    )
    p.add_argument("--schedules", nargs="+", default=["linear", "cosine", "sigmoid"])
    p.add_argument(
        "--samplers",
        nargs="+",
        type=sampler_spec,
        help="name:steps[:spacing] entries, e.g. ddpm:100 ddim:5 ddim:10:leading (spacing: "
        "which steps a strided sampler visits, default trailing; name: ddpm, ddpm_beta, ddim "
        "or a --plugin file's sampler). Default: ddpm:100 and ddim:50/20/10/5; "
        "--protocol scratch adds ddim:50/20/10/5:leading",
    )
    p.add_argument("--finetune-epochs", type=int, default=1)
    p.add_argument("--finetune-lr", type=float, default=3e-4)
    p.add_argument(
        "--clip-x0",
        type=lambda v: None if v.lower() in ("none", "null") else float(v),
        default=5.0,
        help="diffusion.clip_x0 of every fine-tuned model (diffusion units; 'none': exact)",
    )
    p.add_argument(
        "--protocol",
        choices=("finetune", "scratch"),
        default="finetune",
        help="finetune: --base fine-tuned under each schedule; scratch: --base's recipe "
        "trained under each schedule from the start",
    )
    p.add_argument(
        "--scratch-out",
        default="runs/sched-train",
        help="--protocol scratch: each schedule's reproduce_ngsim.py --out is <this>/<schedule>",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="--protocol scratch: a config override for every schedule's training",
    )
    p.add_argument(
        "--plugin",
        action="append",
        default=[],
        help="a .py file to import first: its registered schedules and its samplers (module "
        "attributes) join --schedules and --samplers",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--write", default=str(REPO / "docs" / "results.md"))
    p.add_argument(
        "--plot",
        help="the figure (default docs/figures/schedules.png; --protocol scratch: "
        "docs/figures/schedules_scratch.png)",
    )
    args = p.parse_args(argv)
    if args.samplers is None:
        args.samplers = [("ddpm", 100, "trailing")] + [("ddim", n, "trailing") for n in DDIM_STEPS]
        if args.protocol == "scratch":
            args.samplers += [("ddim", n, "leading") for n in DDIM_STEPS]
    if args.plot is None:
        name = "schedules.png" if args.protocol == "finetune" else "schedules_scratch.png"
        args.plot = str(REPO / "docs" / "figures" / name)
    if args.set and args.protocol != "scratch":
        p.error("--set applies to --protocol scratch only (a fine-tune keeps its base's config)")
    from cdstraj_jax.errors import InputError

    try:
        (run_scratch if args.protocol == "scratch" else run)(args, argv)
    except InputError as e:  # e.g. a stale fine-tune: one line, exit status 2
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


def row_key(r: dict) -> tuple:
    """What identifies a scored row: its schedule, sampler, seed, spacing and (scratch
    protocol) the fingerprint of the run it scored; rows from before a field: its default."""
    return (
        r["schedule"],
        r["method"],
        r["steps"],
        r.get("seed", 0),
        spacing_of(r),
        r.get("run_fingerprint"),
    )


def load_rows(cache: Path) -> dict[tuple, dict]:
    """The scored rows of a study's ``.jsonl`` cache, by :func:`row_key`."""
    if not cache.exists():
        return {}
    rows = (json.loads(line) for line in cache.read_text().splitlines())
    return {row_key(r): r for r in rows}


def score_rows(
    cache: Path,
    done: dict,
    sched: str,
    args,
    data: FullFutureSplit,
    load,
    tag: dict,
    head: str,
    plugins: list | None = None,
) -> list[dict]:
    """Every ``args.samplers`` row of one schedule's model, scored once and cached.

    Args:
        cache: the study's ``.jsonl`` file (a new row is appended when it is scored).
        done: :func:`load_rows` of it, updated in place.
        data: the windows to score.
        load: ``() -> (cfg, params, ...)`` (``load_run``), called once, and only if a row is
            missing.
        tag: further fields of every row (``run_fingerprint`` for the scratch protocol).
        head: the commit the new rows are scored at.
        plugins: the ``--plugin`` modules (:func:`load_plugins`), where a sampler that is not
            built in is defined.
    """
    run, rows = None, []
    for method, steps, spacing in args.samplers:
        r = {
            "schedule": sched,
            "method": method,
            "steps": steps,
            "spacing": spacing,
            "seed": args.seed,
            **tag,
        }
        k = row_key(r)
        if k not in done:  # a row of a run retrained since has another fingerprint
            if run is None:
                run = load()[:2]
            r |= {"commit": head, "machine": provenance.machine()}
            sampler = make_sampler(method, steps, spacing, plugins or [], run[0])
            r |= score(*run, data, sampler, args.seed)
            with cache.open("a") as f:
                f.write(json.dumps(r) + "\n")
            done[k] = r
            print(json.dumps(r), flush=True)
        rows.append(done[k])
    return rows


def load_plugins(files: list[str], samplers=()) -> list:
    """Imports each ``--plugin`` file (its ``register_beta_schedule`` calls add schedules; its
    module attributes are the samplers ``--samplers`` may name beyond the built-in ones), and
    checks that every ``samplers`` entry (``(name, steps, spacing)``) makes a sampler.

    Returns:
        The imported modules, for :func:`make_sampler`.

    Raises:
        InputError: a ``--samplers`` entry that names no sampler, or that its sampler refuses.
    """
    modules = []
    for i, f in enumerate(files):
        spec = importlib.util.spec_from_file_location(f"cdstraj_plugin_{i}", f)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        modules.append(module)
    for name, steps, spacing in samplers:  # before any training, not at the first score
        make_sampler(name, steps, spacing, modules)
    return modules


SAMPLER_PROTOCOL = ("stochastic", "timesteps", "coefficients", "update")
"""What a sampler value has (``cdstraj_jax.diffusion.samplers``)."""


def make_sampler(name: str, steps: int, spacing: str, plugins: list, cfg=None):
    """The sampler value of a ``--samplers`` entry ``name:steps:spacing``.

    A built-in name (``diffusion.SAMPLER_NAMES``) is ``diffusion.sampler_from_name``'s, with
    the scored run's ``diffusion.eta`` for DDIM (``cfg``; ``None``: η = 0); any other is the
    attribute ``name`` of the last ``--plugin`` module that defines it, called as
    ``name(steps=steps, spacing=spacing)``.

    Raises:
        InputError: no such sampler, or it refuses the entry (e.g. an unknown spacing).
    """
    from cdstraj_jax import diffusion
    from cdstraj_jax.errors import InputError

    where = f"--samplers {name}:{steps}:{spacing}"
    if name in diffusion.SAMPLER_NAMES:
        eta = cfg.diffusion.eta if cfg is not None and name == "ddim" else 0.0
        try:
            return diffusion.sampler_from_name(name, steps=steps, eta=eta, spacing=spacing)
        except ValueError as e:
            raise InputError(None, f"{where}: {e}") from None
    found = [getattr(m, name) for m in plugins if hasattr(m, name)]
    if not found:
        raise InputError(
            None,
            f"{where}: not a built-in sampler ({', '.join(diffusion.SAMPLER_NAMES)}) nor an "
            "attribute of a --plugin file",
        )
    try:
        sampler = found[-1](steps=steps, spacing=spacing)
    except (TypeError, ValueError) as e:
        raise InputError(None, f"{where}: {e}") from None
    missing = [a for a in SAMPLER_PROTOCOL if not hasattr(sampler, a)]
    if missing:
        raise InputError(None, f"{where}: not a sampler (it lacks {', '.join(missing)})")
    return sampler


def run(args, argv: list[str]) -> None:
    """The study of :func:`main`'s parsed ``args``: fine-tune, score (both cached), write."""
    plugins = load_plugins(args.plugin, args.samplers)
    from cdstraj_jax.data.dataset import SampleDataset
    from cdstraj_jax.evaluation.evaluate import load_run
    from cdstraj_jax.experiments.plan import commit
    from cdstraj_jax.experiments.render import write_doc

    out = Path(args.out)
    data = FullFutureSplit(SampleDataset(out / "samples"), "test")
    study = study_dir(out, args.base, args.finetune_epochs, args.finetune_lr, args.clip_x0)
    study.mkdir(parents=True, exist_ok=True)
    cache = study / "results.jsonl"
    done = load_rows(cache)
    rows = []
    head = commit()
    for sched in args.schedules:
        workdir = finetune(
            out, args.base, sched, args.finetune_epochs, args.finetune_lr, args.clip_x0
        )
        load = functools.partial(load_run, workdir, which="last")
        rows += score_rows(cache, done, sched, args, data, load, {}, head, plugins)
    meta = {
        "windows": data.num,
        "base": args.base,
        "epochs": args.finetune_epochs,
        "clip": args.clip_x0,
        "commit": ", ".join(sorted({r.get("commit", "unrecorded") for r in rows})),
        "machine": "; ".join(sorted({r.get("machine", "unrecorded machine") for r in rows})),
    }
    if args.plot:
        plot_rows(rows, args.plot)
    write_doc(Path(args.write), render(rows, meta, argv, args.plot))
    print(f"wrote {args.write}")


# --------------------------------------------------------------------------------------------
# Protocol "scratch": every schedule's model trained under it from its first step.
# --------------------------------------------------------------------------------------------


def train_from_start(root: Path, base: str, schedule: str, clip: float | None, sets) -> Path:
    """``<root>/<schedule>/us101``: ``reproduce_ngsim.py``'s run ``base`` trained under
    ``schedule`` from its first step (its pre-training too), or found cached by that script.

    Args:
        root: ``--scratch-out``; each schedule's ``reproduce_ngsim.py --out`` is a folder of it.
        base: a run that script plans by default (``sumo-s0``, ``F-s0``, ...).
        schedule: a registered beta schedule, set as ``diffusion.schedule``.
        clip: ``diffusion.clip_x0`` of the training and of every sampler.
        sets: further ``KEY=VALUE`` overrides (before the schedule's, which win).

    Raises:
        InputError: ``base`` is not a run of that script.
    """
    from cdstraj_jax.errors import InputError
    from cdstraj_jax.experiments import cli, plan, runs

    out = root / schedule
    argv = ["--dataset", SCRATCH_DATASET, "--out", str(out), "--only", base]
    clip_set = f"diffusion.clip_x0={'null' if clip is None else clip}"
    for kv in (*sets, f"diffusion.schedule={schedule}", clip_set):
        argv += ["--set", kv]
    args = cli.build_parser().parse_args(argv)
    try:
        planned = plan.experiments(args)
    except ValueError as e:
        raise InputError(None, f"--base {base}: {e}") from None
    if not planned:  # an ensemble of the study (F-ens, sumo-ens) trains no model of its own
        raise InputError(None, f"--base {base}: not a trained run (an ensemble trains nothing)")
    runs.run_dataset(SCRATCH_DATASET, args, plan.invocation_meta(args))
    return out / SCRATCH_DATASET


def trained_model(out: Path, base: str, schedule: str) -> dict:
    """What the study needs of one schedule's trained recipe (``out``: its data set folder).

    Returns:
        ``{"schedule", "workdir", "record", "train_s", "fingerprint"}``; ``train_s`` counts
        the recipe's pre-training too.

    Raises:
        InputError: the run was trained under another schedule than its folder names.
    """
    from cdstraj_jax.errors import InputError

    workdir = out / "runs" / base
    config = workdir / "config.json"
    got = json.loads(config.read_text())["diffusion"]["schedule"]
    if got != schedule:
        raise InputError(config, f"diffusion.schedule: {got!r}, but its study folder is {schedule}")
    record = json.loads((out / f"{base}.json").read_text())
    train_s = record["train_s"]
    pre = record.get("overrides", {}).get("pretrain")
    if pre:
        train_s += json.loads((out / f"{pre}.json").read_text())["train_s"]
    return {
        "schedule": schedule,
        "workdir": workdir,
        "record": record,
        "train_s": train_s,
        "fingerprint": base_fingerprint(workdir),
    }


def scratch_gains(models: list[dict]) -> dict[str, dict | None]:
    """Each model's paired gain over the first one (``1 − RMSE/RMSE_first`` at 1–5 s, with
    the vehicle-clustered bootstrap of the results tables), from the per-window test errors
    ``reproduce_ngsim.py`` left beside each record; ``None`` where a file is missing."""
    from cdstraj_jax.evaluation.significance import load_errors
    from cdstraj_jax.experiments.scores import errors_path
    from cdstraj_jax.experiments.stats import bootstrap_gain

    res, errors = {}, {}
    for m in models:
        path = errors_path(m["workdir"].parents[1] / f"{m['record']['name']}.json")
        res[m["schedule"]] = m["record"]
        if path.exists():
            errors[m["schedule"]] = (*load_errors(path), path)
    ref = models[0]["schedule"]
    return {m["schedule"]: bootstrap_gain(res, errors, [m["schedule"]], ref) for m in models[1:]}


def render_scratch(
    rows: list[dict], models: list[dict], gains: dict, meta: dict, argv, plot
) -> str:
    """The generated block of ``--protocol scratch``: the trained models, then the samplers."""
    from cdstraj_jax.experiments.stats import BOOTSTRAP, rmse
    from cdstraj_jax.experiments.tables import cells, fmt_gain

    ref = models[0]["schedule"]
    best = models[0]["record"]["test"]["best"]
    cfg = models[0]["record"]["config"]["diffusion"]
    lines = [
        SCRATCH_BEGIN,
        "",
        f"Written by `python benchmarks/schedules.py {' '.join(argv)}` (generated). Each "
        f"schedule's model is the `{meta['base']}` recipe of `benchmarks/reproduce_ngsim.py` "
        "trained under that schedule from its first step, x̂₀ clipped to "
        f"±{meta['clip']} diffusion units (`diffusion.clip_x0`) in training and sampling; "
        f"trained at commit(s) {meta['trained_commits']}, scored at commit `{meta['commit']}`, "
        f"{meta['machine']}.",
        "",
        f"The trained models on the whole test split ({best['samples']} windows), each with "
        f"its config's sampler ({cfg['sampler']}, {cfg['sampler_steps']} steps, K = "
        f"{cfg['num_units']}), its best checkpoint on validation; the gain over `{ref}` is "
        "paired on the same test vehicles (95 % interval from "
        f"{BOOTSTRAP['num_resamples']} resamples; positive: better than "
        f"`{ref}`):",
        "",
        "| schedule | 1 s | 2 s | 3 s | 4 s | 5 s | NLL (nats) | best val mean (m) "
        f"| training (s) | gain over {ref} at 4 s | at 5 s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in models:
        rec = m["record"]
        val = next(iter(rec["summary"]["best"].values()), None)
        g = gains.get(m["schedule"])
        g4, g5 = ("–", "–") if g is None else (fmt_gain(g["horizons"][h]) for h in ("4s", "5s"))
        lines.append(
            f"| {m['schedule']} | {cells(rmse(rec))} | "
            f"{rec['test']['best']['nll']:.2f} | {'–' if val is None else f'{val:.2f}'} | "
            f"{m['train_s']:.0f} | {g4} | {g5} |"
        )
    lines += [
        "",
        f"Each sampler on the {meta['windows']} test windows with a true 5 s position:",
        "",
        *sampler_table(rows),
        *figure_link(plot, "schedule study, trained from the start"),
        "",
        SCRATCH_END,
    ]
    return "\n".join(lines)


def run_scratch(args, argv: list[str]) -> None:
    """``--protocol scratch``: train (cached), score every sampler (cached), write the block.

    Raises:
        InputError: a bad ``--base``, a run of another schedule, or schedules whose test
            windows differ.
    """
    plugins = load_plugins(args.plugin, args.samplers)
    from cdstraj_jax.data.dataset import SampleDataset
    from cdstraj_jax.errors import InputError
    from cdstraj_jax.evaluation.evaluate import load_run
    from cdstraj_jax.experiments.plan import commit
    from cdstraj_jax.experiments.render import write_doc

    root = Path(args.scratch_out)
    root.mkdir(parents=True, exist_ok=True)
    cache = root / f"{args.base}-clip{args.clip_x0}.jsonl"
    done = load_rows(cache)
    rows, models, windows = [], [], None
    head = commit()
    for sched in args.schedules:
        out = train_from_start(root, args.base, sched, args.clip_x0, args.set)
        model = trained_model(out, args.base, sched)
        models.append(model)
        samples = SampleDataset(out / "samples")
        data = FullFutureSplit(samples, "test")
        if windows is not None and data.num != windows:
            raise InputError(out / "samples", f"{data.num} test windows at 5 s, {windows} before")
        windows = data.num
        load = functools.partial(load_run, model["workdir"], which="best", data=samples)
        tag = {"run_fingerprint": model["fingerprint"]}
        rows += score_rows(cache, done, sched, args, data, load, tag, head, plugins)
    meta = {
        "windows": windows,
        "base": args.base,
        "clip": args.clip_x0,
        "commit": ", ".join(sorted({r.get("commit", "unrecorded") for r in rows})),
        "trained_commits": ", ".join(sorted({f"`{m['record']['commit']}`" for m in models})),
        "machine": "; ".join(
            sorted(
                {r.get("machine", "unrecorded machine") for r in rows}
                | {m["record"].get("machine", "unrecorded machine") for m in models}
            )
        ),
    }
    if args.plot:
        plot_rows(rows, args.plot)
    text = render_scratch(rows, models, scratch_gains(models), meta, argv, args.plot)
    write_doc(Path(args.write), text)
    print(f"wrote {args.write}")


if __name__ == "__main__":
    main()
