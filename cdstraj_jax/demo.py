"""``cdstraj demo``: the main job on the bundled data, end to end, printing where outputs are.

bundled congested SUMO tracks → windowed samples → train (:func:`demo_config`) → evaluate
against the constant-velocity baseline on the test split → plot scenes and training curves.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path

from cdstraj_jax.config import Config, DataConfig, DiffusionConfig, ModelConfig, TrainConfig
from cdstraj_jax.errors import InputError, Terminated


def demo_config() -> Config:
    """The demo configuration (``configs/demo.py`` returns it)."""
    return Config(
        name="demo",
        # a t0 every 0.7 s: 31.5k training windows, what one epoch per stage covers in the
        # 3-minute budget on 2 cores (every 0.5 s gives 26 % at 5 s on validation, but takes
        # 4 minutes; every 1 s only 13 %)
        # val and test a t0 every 1 s: 2.8k and 5.5k windows, seconds of evaluation fewer
        data=DataConfig(t0_stride=7, eval_t0_stride=10),
        model=ModelConfig(
            embed_dim=16,
            encoder_dim=32,
            num_heads=2,
            head_dim=16,
            decoder_dim=64,
            context_dim=64,
            context_layers=1,
            context_ffn_dim=128,
            denoiser_hidden=(128, 128),
            omega_dim=64,
            # the nearest 12 of the 39 grid slots: dense traffic fills most of them, and the
            # far ones cost a fifth of the step time
            max_neighbours=12,
            # CV from the last history step, as the baseline extrapolates: SUMO's positions
            # carry no noise to average out, and on validation it is 6 % better (mean RMSE
            # 2.22 m against 2.36 m with the 3-frame default; docs/results.md)
            cv_lookback_frames=1,
        ),
        diffusion=dataclasses.replace(
            DiffusionConfig(), max_neighbours=6, train_units=2, num_units=8, sampler_steps=5
        ),
        train=TrainConfig(
            batch_size=64,
            # 4e-3 against 2e-3: validation mean RMSE 2.86 against 2.90 m (one seed each)
            learning_rate=4e-3,
            mse_epochs=1,
            nll_epochs=1,
            # lane changes are 12 % of the windows: at weight 1 the lateral head learns the
            # majority class (validation accuracy 0.876 against a 0.875 share, a t0 every
            # 0.5 s), at 4 it reaches 0.909 (docs/results.md, the demo)
            maneuver_weight=4.0,
            warmup_steps=50,
            checkpoint_every_steps=1000,
            val_num_units=4,
            mirror_prob=0.5,
        ),
    )


OUTPUTS = ("samples", "train", "results.json", "figures")
"""What :func:`run_demo` writes in its workdir; ``--overwrite`` removes these and nothing else."""


def _remove_demo_outputs(workdir: Path) -> None:
    """Removes an earlier demo's outputs from ``workdir``, after checking that it holds nothing
    else (an atomic write's leftover ``.NAME.*.tmp`` counts as the demo's)."""
    if not workdir.is_dir():
        raise InputError(workdir, "is not a directory")

    def ours(p: Path) -> bool:
        if p.name.startswith(".") and p.name.endswith(".tmp"):
            return p.name[1:].split(".")[0] in {o.split(".")[0] for o in OUTPUTS}
        return p.name in OUTPUTS

    foreign = sorted(p.name for p in workdir.iterdir() if not ours(p))
    if (workdir / "train").exists() and not (workdir / "train" / "config.json").exists():
        foreign.insert(0, "train")
    if foreign:
        raise InputError(
            workdir,
            f"holds '{foreign[0]}', which is not a demo output; --overwrite replaces only "
            f"{', '.join(OUTPUTS)}: use another --workdir",
        )
    for p in workdir.iterdir():
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def run_demo(
    workdir: str | os.PathLike,
    *,
    overwrite: bool = False,
    cfg: Config | None = None,
    tracks: str | os.PathLike | None = None,
    progress: bool = True,
) -> dict:
    """Runs the whole demo in ``workdir`` and returns the evaluation results.

    Writes ``workdir/samples`` (sample shards), ``workdir/train`` (checkpoints, metrics,
    TensorBoard), ``workdir/results.json`` (the model and CV on the test split) and
    ``workdir/figures/*.png``. An existing ``workdir`` is refused unless ``overwrite``, which
    removes an earlier demo's :data:`OUTPUTS` and refuses a directory holding anything else.
    """
    workdir = Path(workdir)
    if workdir.exists():
        if not overwrite:
            raise InputError(workdir, "exists; pass --overwrite to replace it")
        _remove_demo_outputs(workdir)
    from cdstraj_jax.data.bundled import bundled_tracks_path
    from cdstraj_jax.data.pipeline import format_summary, inspect, make_windows
    from cdstraj_jax.evaluation.evaluate import evaluate_run
    from cdstraj_jax.io import write_json
    from cdstraj_jax.training.loop import train
    from cdstraj_jax.viz import plot_run

    cfg = demo_config() if cfg is None else cfg
    start = time.perf_counter()
    tracks = bundled_tracks_path() if tracks is None else Path(tracks)
    print(f"[demo] tracks: {tracks}")
    print(format_summary(inspect(tracks)))
    samples = workdir / "samples"
    summary = make_windows(tracks, samples, cfg.data)
    print(f"[demo] samples: {samples} ({_since(start)})")
    print(format_summary(summary["splits"]))
    run = workdir / "train"
    out = train(cfg, run, samples, progress=progress)
    if out["status"] == "interrupted":  # train checkpointed and returned: the demo stops too
        raise Terminated(143) if out.get("signal") == "SIGTERM" else KeyboardInterrupt
    print(f"[demo] trained {out['step']} steps: {run} ({_since(start)})")
    print("[demo] evaluating on the test and validation splits ...", flush=True)
    results = {
        "model": evaluate_run(run, samples, "test", progress=progress),
        "cv": evaluate_run(run, samples, "test", baseline="cv"),
        "val": evaluate_run(run, samples, "val", progress=progress),
    }
    write_json(workdir / "results.json", results)
    figures = []
    print("[demo] plotting 4 test scenes and the training curves ...", flush=True)
    try:
        figures = plot_run(run, samples, workdir / "figures", split="test", num=4, tracks=tracks)
    except InputError as e:  # matplotlib missing: everything else is done
        print(f"[demo] no figures: {e}")
    print(f"[demo] done ({_since(start)})")
    print(report(results, summary["splits"], workdir, figures))
    return results


def _since(start: float) -> str:
    return f"{time.perf_counter() - start:.0f} s since the start"


def report(results: dict, splits: dict, workdir: Path, figures: list[str]) -> str:
    """The demo's closing summary: the RMSE table with the gain over constant velocity, the
    maneuver accuracies beside the majority class's share, and where the outputs are.

    Args:
        results: ``{"model", "cv", "val"}`` results of :func:`evaluate_run` (test, test, val).
        splits: the sample directory's split summary (class counts per split).
    """
    model, cv = results["model"]["rmse_m"], results["cv"]["rmse_m"]
    n = results["model"]["samples"]
    lines = [f"[demo] RMSE on the test split (m), {n} windows:"]
    lines.append(f"{'':>10}" + "".join(f"{h:>8}" for h in cv))
    for name, row in (("model", model), ("CV", cv)):
        lines.append(f"{name:>10}" + "".join(f"{v:8.2f}" for v in row.values()))
    gains = {h: 100.0 * (1.0 - model[h] / cv[h]) for h in cv}
    lines.append(f"{'gain':>10}" + "".join(f"{g:7.1f}%" for g in gains.values()))
    if gains["5s"] < 10.0:
        lines.append(
            f"[demo] the model is {gains['5s']:.1f} % better than CV at 5 s: a small margin on "
            "a small test split"
            if gains["5s"] > 0
            else f"[demo] the model is {-gains['5s']:.1f} % worse than CV at 5 s"
        )
    val = results["val"]
    for key, classes in (("lat", "lat_maneuver"), ("lon", "lon_maneuver")):
        counts = splits["val"][classes]
        total = max(sum(counts.values()), 1)
        majority, count = max(counts.items(), key=lambda kv: kv[1])
        acc = val.get(f"{key}_accuracy")
        verdict = "" if acc is None else (" (no better)" if acc <= count / total else "")
        acc_text = "-" if acc is None else f"{acc:.3f}"
        lines.append(
            f"[demo] {'lateral' if key == 'lat' else 'longitudinal'} maneuver accuracy on "
            f"validation {acc_text}, majority class '{majority}' {count / total:.3f}{verdict}"
        )
    lines.append(f"[demo] results: {workdir / 'results.json'}")
    if figures:
        lines.append(f"[demo] figures: {Path(figures[0]).parent} ({len(figures)} PNGs)")
        lines.append(f"[demo] look at them: xdg-open {figures[0]}")
    return "\n".join(lines)
