"""``cdstraj demo``: the main job on the bundled data, end to end, printing where outputs are.

bundled SUMO highway tracks → windowed samples → train (:func:`demo_config`) → evaluate
against the constant-velocity baseline on the test split → plot scenes and training curves.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

from cdstraj_jax.config import Config, DataConfig, DiffusionConfig, ModelConfig, TrainConfig
from cdstraj_jax.errors import InputError, Terminated


def demo_config() -> Config:
    """The demo configuration (``configs/demo.py`` returns it)."""
    return Config(
        name="demo",
        data=DataConfig(t0_stride=5),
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
        ),
        diffusion=dataclasses.replace(
            DiffusionConfig(), max_neighbours=6, train_units=2, num_units=8, sampler_steps=5
        ),
        train=TrainConfig(
            batch_size=64,
            learning_rate=2e-3,
            mse_epochs=2,
            nll_epochs=3,
            warmup_steps=50,
            checkpoint_every_steps=200,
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
    tracks = bundled_tracks_path()
    print(f"[demo] bundled tracks: {tracks}")
    print(format_summary(inspect(tracks)))
    samples = workdir / "samples"
    summary = make_windows(tracks, samples, cfg.data)
    print(f"[demo] samples: {samples}")
    print(format_summary(summary["splits"]))
    run = workdir / "train"
    out = train(cfg, run, samples, progress=progress)
    if out["status"] == "interrupted":  # train checkpointed and returned: the demo stops too
        raise Terminated(143) if out.get("signal") == "SIGTERM" else KeyboardInterrupt
    print(f"[demo] trained {out['step']} steps: {run}")
    results = {
        "model": evaluate_run(run, samples, "test"),
        "cv": evaluate_run(run, samples, "test", baseline="cv"),
    }
    write_json(workdir / "results.json", results)
    print("[demo] RMSE on the test split (m):")
    print(f"{'':>8}" + "".join(f"{h:>8}" for h in results["cv"]["rmse_m"]))
    for name in ("model", "cv"):
        row = results[name]["rmse_m"]
        print(f"{name:>8}" + "".join(f"{v:8.2f}" for v in row.values()))
    figures = []
    try:
        figures = plot_run(run, samples, workdir / "figures", split="test", num=4)
    except InputError as e:  # matplotlib missing: everything else is done
        print(f"[demo] no figures: {e}")
    print(f"[demo] results: {workdir / 'results.json'}")
    for f in figures:
        print(f"[demo] figure: {f}")
    return results
