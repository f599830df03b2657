"""The schedule study: accuracy against wall time for noise schedules × reverse samplers.

Usage:
    python benchmarks/schedules.py [--out runs/reproduce/us101] [--base sumo-s0]
        [--schedules linear cosine sigmoid] [--samplers ddpm:100 ddim:50 ddim:20 ddim:10 ddim:5]
        [--finetune-epochs 1] [--plugin my_schedules.py] [--write docs/results.md]
        [--plot docs/figures/schedules.png]

Protocol. The denoiser ``ε_θ(x, δ, C)`` is conditioned on the step index, so a model trained
under one β schedule cannot simply be sampled under another. Each schedule's model is
therefore the trained full model (``<out>/runs/<base>``, from
``benchmarks/reproduce_ngsim.py``) fine-tuned for ``--finetune-epochs`` NLL epochs under that
schedule (``train.init_from``; the linear schedule gets the same fine-tuning, so every row has
the same training budget). Each fine-tuned model is then scored with every sampler on the
test windows that have a true position at 5 s (the only windows RMSE at 5 s counts, which
keeps DDPM-100 affordable on 2 cores): RMSE at 5 s of the target, minADE/minFDE of the
diffusion's neighbour futures (K units), and the wall time per 1,000 windows (after one
compiled warm-up batch). Every model samples with ``x̂_0`` clipped to ``±--clip-x0``
(``diffusion.clip_x0``, default 5 units = 25 m of residual): the cosine schedule's
``ᾱ_Γ ≈ 10⁻⁵`` amplifies any error of ``ε̂`` at the noisiest step by ~300×, and unclipped it
sends units thousands of metres away (``--clip-x0 none`` shows it).

Adding a schedule or a sampler: register it in a Python file with
:func:`cdstraj_jax.diffusion.register_beta_schedule` or
:func:`cdstraj_jax.diffusion.register_sampler`, pass the file with ``--plugin`` and its name
with ``--schedules`` / ``--samplers name:steps``, and rerun this command.

Caching. Each study's fine-tunes and scored rows live in ``<out>/schedules/<study>/``, where
``<study>`` names the base run and the fine-tuning settings (``sumo-s0-ft1-lr0.0003-clip5.0``),
so changing ``--base``, ``--finetune-epochs``, ``--finetune-lr`` or ``--clip-x0`` starts a new
study instead of reusing another one's models. Each fine-tune records a fingerprint of the base
run it started from (its config and best checkpoint step); if the base has been retrained since,
the study is refused (exit status 2) rather than mixing models.
"""

from __future__ import annotations

import argparse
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


def score(cfg, params, data: FullFutureSplit, method: str, steps: int, seed: int) -> dict:
    """One sampler's metrics and wall time for a fine-tuned model's ``(cfg, params)``."""
    import jax

    from cdstraj_jax.evaluation.evaluate import evaluate_params

    kw = dict(method=method, num_inference_steps=steps, batch_size=cfg.train.eval_batch_size)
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
        "| schedule | sampler | steps | RMSE 5 s (m) | nbr minADE (m) | nbr minFDE (m) "
        "| s / 1000 windows |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['schedule']} | {r['method']} | {r['steps']} | {r['rmse_5s_m']:.2f} | "
            f"{r['nbr_min_ade_m']:.2f} | {r['nbr_min_fde_m']:.2f} | {r['s_per_1000']:.1f} |"
        )
    if plot:
        path = Path(plot).resolve()
        docs = REPO / "docs"
        rel = path.relative_to(docs).as_posix() if path.is_relative_to(docs) else str(path)
        lines += ["", f"![schedule study]({rel})"]
    lines += ["", END]
    return "\n".join(lines)


def plot_rows(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for sched in dict.fromkeys(r["schedule"] for r in rows):
        rs = sorted((r for r in rows if r["schedule"] == sched), key=lambda r: r["s_per_1000"])
        x = [r["s_per_1000"] for r in rs]
        for ax, key in zip(axes, ("rmse_5s_m", "nbr_min_fde_m"), strict=True):
            ax.plot(x, [r[key] for r in rs], marker="o", label=sched)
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


def sampler_spec(spec: str) -> tuple[str, int]:
    """``"ddim:20"`` -> ``("ddim", 20)``: a ``--samplers`` entry, checked once, at parsing."""
    method, _, steps = spec.partition(":")
    if not method or not steps.isdigit() or int(steps) < 1:
        raise argparse.ArgumentTypeError(f"{spec}: expected name:steps, e.g. ddim:20")
    return method, int(steps)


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
        default=[("ddpm", 100), ("ddim", 50), ("ddim", 20), ("ddim", 10), ("ddim", 5)],
        help="name:steps entries, e.g. ddpm:100 ddim:5",
    )
    p.add_argument("--finetune-epochs", type=int, default=1)
    p.add_argument("--finetune-lr", type=float, default=3e-4)
    p.add_argument(
        "--clip-x0",
        type=lambda v: None if v.lower() in ("none", "null") else float(v),
        default=5.0,
        help="diffusion.clip_x0 of every fine-tuned model (diffusion units; 'none': exact)",
    )
    p.add_argument("--plugin", action="append", default=[], help="a .py file to import first")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--write", default=str(REPO / "docs" / "results.md"))
    p.add_argument("--plot", default=str(REPO / "docs" / "figures" / "schedules.png"))
    args = p.parse_args(argv)
    from cdstraj_jax.errors import InputError

    try:
        run(args, argv)
    except InputError as e:  # e.g. a stale fine-tune: one line, exit status 2
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


def run(args, argv: list[str]) -> None:
    """The study of :func:`main`'s parsed ``args``: fine-tune, score (both cached), write."""
    for i, f in enumerate(args.plugin):
        spec = importlib.util.spec_from_file_location(f"cdstraj_plugin_{i}", f)
        spec.loader.exec_module(importlib.util.module_from_spec(spec))
    sys.path.insert(0, str(REPO / "benchmarks"))
    from reproduce_ngsim import commit, write_doc

    from cdstraj_jax.data.dataset import SampleDataset
    from cdstraj_jax.evaluation.evaluate import load_run

    out = Path(args.out)
    data = FullFutureSplit(SampleDataset(out / "samples"), "test")
    study = study_dir(out, args.base, args.finetune_epochs, args.finetune_lr, args.clip_x0)
    study.mkdir(parents=True, exist_ok=True)
    cache = study / "results.jsonl"
    done = {}
    if cache.exists():
        for line in cache.read_text().splitlines():
            r = json.loads(line)
            done[(r["schedule"], r["method"], r["steps"], r.get("seed", 0))] = r
    rows = []
    head = commit()
    for sched in args.schedules:
        workdir = finetune(
            out, args.base, sched, args.finetune_epochs, args.finetune_lr, args.clip_x0
        )
        run = None  # (cfg, params), restored once per schedule and only if a row is missing
        for method, steps in args.samplers:
            k = (sched, method, steps, args.seed)
            if k not in done:
                if run is None:
                    run = load_run(workdir, which="last")[:2]
                r = {
                    "schedule": sched,
                    "method": method,
                    "steps": steps,
                    "seed": args.seed,
                    "commit": head,
                    "machine": provenance.machine(),
                }
                r |= score(*run, data, method, steps, args.seed)
                with cache.open("a") as f:
                    f.write(json.dumps(r) + "\n")
                done[k] = r
                print(json.dumps(r), flush=True)
            rows.append(done[k])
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


if __name__ == "__main__":
    main()
