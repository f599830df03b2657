"""The ``cdstraj`` command's arguments: :func:`build_parser`, every subcommand and its flags.

Each subcommand's ``func`` is its ``cmd_*`` function in :mod:`cdstraj_jax.cli_commands`.
Building and parsing import no JAX (the choices of ``--sampler``, ``--spacing`` and ``--point``
are spelled out here for that; tests check them against the library's).
"""

from __future__ import annotations

import argparse

from cdstraj_jax.cli_commands import (
    cmd_compare,
    cmd_convert,
    cmd_demo,
    cmd_evaluate,
    cmd_inspect,
    cmd_plot,
    cmd_predict,
    cmd_simulate,
    cmd_train,
    cmd_windows,
)

SAMPLER_CHOICES = ("ddpm", "ddpm_beta", "ddim")
"""``--sampler`` (``diffusion.SAMPLER_NAMES``; spelled out so parsing imports no jax)."""
SPACING_CHOICES = ("trailing", "leading", "linspace")
"""``--spacing`` (``diffusion.TIMESTEP_SPACINGS``)."""


def _add_sampling_args(q) -> None:
    g = q.add_argument_group(
        "sampling (with none of --sampler/--inference-steps/--eta/--spacing, the run's own "
        "sampler from its config; with any, the others take the defaults shown)"
    )
    g.add_argument("--sampler", choices=SAMPLER_CHOICES, help="reverse sampler (default: ddim)")
    g.add_argument(
        "--inference-steps",
        type=int,
        help="reverse steps visited (default: 10 for ddim, every one of Γ for ddpm)",
    )
    g.add_argument("--eta", type=float, help="DDIM's η, 0 deterministic (default: 0)")
    g.add_argument(
        "--spacing",
        choices=SPACING_CHOICES,
        help="which steps a strided sampler visits (default: trailing)",
    )
    g.add_argument(
        "--units",
        type=int,
        help="K diffusion units per neighbour (default: the run's diffusion.num_units)",
    )


def _add_prediction_args(q) -> None:
    _add_sampling_args(q)
    q.add_argument(
        "--point",
        default="mode",
        # evaluate.POINTS' keys; spelled out so that parsing imports no jax (a test checks it)
        choices=("mode", "mean"),
        help="RMSE of the most probable mode (the paper's protocol) or of the mixture mean",
    )


class _Help(argparse.HelpFormatter):
    """Help that ends every option's text with its default, where it has one."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if "%(default)" in text or "default:" in text or default is None or default is False:
            return text
        if action.default is argparse.SUPPRESS or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


def build_parser() -> argparse.ArgumentParser:
    from cdstraj_jax import __version__
    from cdstraj_jax.data.formats import FORMATS

    p = argparse.ArgumentParser(
        prog="cdstraj",
        description="CDSTraj in JAX: trajectory data pipeline, training and evaluation.",
    )
    p.add_argument("--version", action="version", version=f"cdstraj-jax {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    c = sub.add_parser("convert", help="source files -> Parquet track table (metres, seconds)")
    c.add_argument("format", choices=FORMATS, help="source format")
    c.add_argument("inputs", nargs="+", metavar="INPUT", help="source files or directories")
    c.add_argument("--out", required=True, help="track table to write (.parquet)")
    c.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    c.add_argument("--map", help="column mapping for 'tracks', e.g. id=vehicle,x=pos_x,t=time")
    c.add_argument("--units", help="length unit of the source: m or ft")
    c.add_argument("--time-unit", dest="time_unit", help="time unit of the source: s or ms")
    c.add_argument("--hz", type=float, help="frame rate when the source has frames only")
    c.add_argument("--net", help="SUMO .net.xml (lane counts for the sumo reader)")
    c.add_argument("--workers", type=int, help="parallel reader processes (commonroad)")
    c.add_argument("--option", action="append", metavar="KEY=VALUE", help="other reader option")
    c.set_defaults(func=cmd_convert)

    w = sub.add_parser("windows", help="track table -> windowed sample shards + manifest")
    w.add_argument("tracks", help="track table (.parquet) from `cdstraj convert`")
    w.add_argument("--out", required=True, help="sample directory to create")
    w.add_argument("--config", help="config file (configs/NAME.py); its data section is used")
    w.add_argument(
        "--set", action="append", metavar="KEY=VALUE", help="override, e.g. data.t0_stride=2"
    )
    w.add_argument("--overwrite", action="store_true", help="replace an existing directory")
    w.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="processes that window time buckets (default: one per CPU, at most 8; tables "
        "under 200,000 rows are windowed in one process)",
    )
    w.set_defaults(func=cmd_windows)

    i = sub.add_parser(
        "inspect",
        help="summarise a track table, a sample directory, a training run or a predictions file",
    )
    i.add_argument("path", help="a track table, sample directory, run workdir or predictions")
    i.set_defaults(func=cmd_inspect)

    s = sub.add_parser("simulate", help="SUMO highway simulation -> track table (extra 'sim')")
    s.add_argument("--out", required=True, help="track table to write (.parquet)")
    s.add_argument(
        "--config",
        help="file whose get_config() returns a SimConfig (e.g. configs/sumo_us101.py)",
    )
    s.add_argument(
        "--set", action="append", metavar="KEY=VALUE", help="SimConfig override, e.g. lanes=4"
    )
    seed = s.add_mutually_exclusive_group()
    seed.add_argument("--seed", type=int, default=None, help="SUMO seed (default: the config's)")
    seed.add_argument(
        "--seeds", type=int, nargs="+", help="one simulation (one scene) per seed, one table"
    )
    s.add_argument(
        "--duration",
        type=float,
        default=None,
        help="recorded seconds per scene after the warm-up (default: the config's, else 600)",
    )
    s.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    s.set_defaults(func=cmd_simulate)

    t = sub.add_parser("train", help="train a model on sample shards (two stages: MSE, NLL)")
    t.add_argument("--config", required=True, help="config file, e.g. configs/demo.py")
    t.add_argument("--workdir", required=True, help="checkpoints, metrics.jsonl, tb/, config.json")
    t.add_argument("--data", help="sample directory (default: the config's train.data_dir)")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="config override")
    t.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    dist = t.add_argument_group(
        "several processes (hosts)",
        "run the same command in every process, with one shared --workdir; any of these "
        "joins the run with jax.distributed.initialize (CPU collectives: gloo)",
    )
    dist.add_argument(
        "--distributed",
        action="store_true",
        help="join a multi-process run described by the cluster environment (Slurm, "
        "Open MPI, a Cloud TPU pod, JAX_COORDINATOR_ADDRESS)",
    )
    dist.add_argument(
        "--coordinator", metavar="HOST:PORT", help="process 0's address, e.g. 127.0.0.1:12355"
    )
    dist.add_argument("--num-processes", type=int, metavar="N", help="processes in the run")
    dist.add_argument("--process-id", type=int, metavar="I", help="this process's index, 0 to N-1")
    t.set_defaults(func=cmd_train)

    def add_run_args(q, *, data_required=True, workdir=True):
        if workdir:
            q.add_argument("--workdir", help="a training run's workdir")
            q.add_argument(
                "--ensemble",
                nargs="+",
                metavar="RUN",
                help="these runs' workdirs as one ensemble (mean point, pooled mixture), "
                "instead of --workdir",
            )
        q.add_argument("--data", required=data_required, help="sample directory")
        q.add_argument(
            "--split", default="test", choices=("train", "val", "test"), help="split to score"
        )
        q.add_argument(
            "--checkpoint", default="best", choices=("best", "last"), help="checkpoint of the run"
        )
        q.add_argument("--seed", type=int, default=0, help="seed of the diffusion sampling")

    e = sub.add_parser("evaluate", help="RMSE at 1-5 s, NLL, ADE/FDE, minADE/FDE on a split")
    add_run_args(e)
    e.add_argument("--baseline", choices=("cv", "ca"), help="evaluate a physics baseline")
    _add_prediction_args(e)
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.set_defaults(func=cmd_evaluate)

    cp = sub.add_parser(
        "compare",
        help="RMSE of A against B at 1-5 s with vehicle-clustered bootstrap intervals",
    )
    cp.add_argument(
        "a",
        nargs="+",
        metavar="RUN",
        help="training runs' workdirs (e.g. seeds, averaged) or a baseline: cv, ca",
    )
    cp.add_argument(
        "--against",
        dest="b",
        metavar="REF",
        nargs="+",
        default=["cv"],
        help="the reference: workdirs or a baseline (default: cv)",
    )
    add_run_args(cp, workdir=False)  # the runs are its positional arguments
    _add_prediction_args(cp)
    cp.add_argument(
        "--ensemble",
        action="store_true",
        help="A's runs are one ensemble (mean point, pooled mixture), not seeds averaged",
    )
    cp.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples")
    cp.add_argument("--bootstrap-seed", type=int, default=0, help="seed of the resampling")
    cp.add_argument("--level", type=float, default=0.95, help="coverage of the intervals")
    cp.add_argument("--json", action="store_true", help="print one JSON object")
    cp.set_defaults(func=cmd_compare)

    pr = sub.add_parser("predict", help="write a run's predictions for a split to Parquet")
    add_run_args(pr)
    pr.add_argument("--out", required=True, help="predictions file (.parquet)")
    pr.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    pr.add_argument(
        "--target-samples",
        type=int,
        default=0,
        metavar="K",
        help="also write K futures of each target drawn from its predicted maneuver mixture",
    )
    _add_sampling_args(pr)
    pr.set_defaults(func=cmd_predict)

    pl = sub.add_parser("plot", help="scene PNGs of a run's predictions and its training curves")
    add_run_args(pl)
    pl.add_argument("--out", required=True, help="directory for the PNGs")
    pl.add_argument("--num", type=int, default=4, help="scenes to draw")
    pl.add_argument("--overwrite", action="store_true", help="replace figures in --out")
    pl.add_argument(
        "--tracks", default=None, help="the track table --data was windowed from: draw its lanes"
    )
    _add_sampling_args(pl)
    pl.set_defaults(func=cmd_plot)

    d = sub.add_parser("demo", help="the main job on the bundled data")
    d.add_argument("--workdir", default="runs/demo", help="where outputs go")
    d.add_argument(
        "--overwrite", action="store_true", help="replace an earlier demo's outputs in --workdir"
    )
    d.add_argument("--no-progress", action="store_true", help="no progress bar")
    d.set_defaults(func=cmd_demo)

    for command, parser in sub.choices.items():
        parser.formatter_class = _Help
        if command in ("convert", "windows", "inspect", "simulate", "train", "predict"):
            parser.add_argument("--json", action="store_true", help="print one JSON object")
    return p
