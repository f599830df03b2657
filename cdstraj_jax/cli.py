"""The ``cdstraj`` command: argument parsing only; the work lives in the library."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from concurrent.futures.process import BrokenProcessPool

from cdstraj_jax.errors import InputError, Terminated, TrainingDiverged


def _show(args, summary: dict) -> None:
    """A command's summary: readable, or one strict JSON object with ``--json``."""
    if getattr(args, "json", False):
        print(strict_json(summary))
    else:
        from cdstraj_jax.data.pipeline import format_summary

        print(format_summary(summary))


def strict_json(obj) -> str:
    """JSON that any parser reads: a NaN or infinite number (a diverged model's RMSE) is
    written as null, never as the bare NaN token."""
    import json
    import math

    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        return v

    return json.dumps(clean(obj), allow_nan=False)


def _parse_options(pairs):
    out = {}
    for p in pairs or []:
        if "=" not in p:
            raise InputError(None, f"--option {p}: expected key=value")
        k, v = p.split("=", 1)
        out[k.strip().replace("-", "_")] = v.strip()
    return out


def cmd_convert(args):
    from cdstraj_jax.data.pipeline import convert

    options = _parse_options(args.option)
    if args.map:
        from cdstraj_jax.data.formats.tracks_mapping import parse_mapping

        options["mapping"] = parse_mapping(args.map)
    for key in ("units", "hz", "time_unit", "net", "workers"):
        value = getattr(args, key)
        if value is not None:
            options[key] = value
    summary = convert(args.format, args.inputs, args.out, overwrite=args.overwrite, **options)
    _show(args, {"out": args.out, **summary})


def cmd_windows(args):
    from cdstraj_jax.data.pipeline import make_windows

    summary = make_windows(
        args.tracks,
        args.out,
        _load_config(args).data,
        overwrite=args.overwrite,
        workers=args.workers,
    )
    _show(args, summary)


def cmd_inspect(args):
    from cdstraj_jax.data.pipeline import inspect

    _show(args, inspect(args.path))


def cmd_simulate(args):
    from cdstraj_jax.data.sim_scenario import load_sim_config
    from cdstraj_jax.data.simulate import simulate_tracks

    sim = load_sim_config(args.config, args.set or [], seed=args.seed, duration_s=args.duration)
    seeds = tuple(args.seeds) if args.seeds else None
    summary = simulate_tracks(args.out, sim, overwrite=args.overwrite, seeds=seeds)
    _show(args, summary)


def _load_config(args):
    """The config file's ``get_config()`` (or the defaults) with the ``--set`` overrides."""
    from cdstraj_jax.config import Config, load_config, override

    if args.config:
        return load_config(args.config, args.set or [])
    return override(Config(), args.set or [])


def cmd_train(args):
    distributed = (args.coordinator, args.num_processes, args.process_id)
    if args.distributed or any(v is not None for v in distributed):
        # before anything else touches JAX
        from cdstraj_jax.training.distributed import initialize

        initialize(*distributed)
    from cdstraj_jax.training.loop import train

    cfg = _load_config(args)
    data = args.data or cfg.train.data_dir
    if not data:
        raise InputError(None, "no samples: pass --data DIR or set train.data_dir")
    summary = train(cfg, args.workdir, data, resume=args.resume, progress=not args.no_progress)
    _show(args, summary)
    if summary["status"] == "interrupted":
        print(f"interrupted at step {summary['step']}; continue with --resume", file=sys.stderr)
        if summary.get("signal"):  # 130 for SIGINT, 143 for SIGTERM, as a shell reports them
            return 128 + signal.Signals[summary["signal"]].value


SAMPLER_CHOICES = ("ddpm", "ddpm_beta", "ddim")
"""``--sampler`` (``diffusion.SAMPLER_NAMES``; spelled out so parsing imports no jax)."""
SPACING_CHOICES = ("trailing", "leading", "linspace")
"""``--spacing`` (``diffusion.TIMESTEP_SPACINGS``)."""


def _sampling_kwargs(args) -> dict:
    """The sampler value and ``K`` that the sampling flags ask for (see
    :func:`_add_sampling_args`): ``None`` for what the run's own config should decide."""
    flags = (args.sampler, args.inference_steps, args.eta, args.spacing)
    sampler = None
    if any(f is not None for f in flags):
        from cdstraj_jax import diffusion

        name = args.sampler or "ddim"
        steps = args.inference_steps
        if steps is None and name == "ddim":
            steps = 10
        try:
            sampler = diffusion.sampler_from_name(
                name, steps=steps, eta=args.eta or 0.0, spacing=args.spacing or "trailing"
            )
        except ValueError as e:
            raise InputError(None, f"--sampler {name}: {e}") from None
    return {"sampler": sampler, "num_units": args.units}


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


def _prediction_kwargs(args) -> dict:
    """How ``evaluate`` and ``compare`` predict with a run (see :func:`_add_prediction_args`)."""
    return {
        "which": args.checkpoint,
        "seed": args.seed,
        "point": args.point,
        **_sampling_kwargs(args),
    }


def _add_prediction_args(q) -> None:
    _add_sampling_args(q)
    q.add_argument(
        "--point",
        default="mode",
        # evaluate.POINTS' keys; spelled out so that parsing imports no jax (a test checks it)
        choices=("mode", "mean"),
        help="RMSE of the most probable mode (the paper's protocol) or of the mixture mean",
    )


def _run_or_ensemble(args):
    """The workdir, or the ``--ensemble`` runs, that a command predicts with: one, not both."""
    if args.ensemble and args.workdir:
        raise InputError(None, "--workdir and --ensemble: give one predictor, not both")
    if not (args.ensemble or args.workdir):
        raise InputError(None, f"{args.command} needs --workdir or --ensemble")
    return args.ensemble or args.workdir


def cmd_evaluate(args):

    from cdstraj_jax.evaluation.evaluate import evaluate_run

    if args.ensemble and args.baseline:
        raise InputError(None, "--baseline and --ensemble: give one predictor, not both")
    if not (args.ensemble or args.workdir or args.baseline):
        raise InputError(None, "evaluate needs --workdir, --ensemble or --baseline")
    # a baseline may take its windowing from --workdir's config
    result = evaluate_run(
        args.workdir if args.baseline else _run_or_ensemble(args),
        args.data,
        args.split,
        baseline=args.baseline,
        **_prediction_kwargs(args),
    )
    _show(args, result)


def cmd_compare(args):

    from cdstraj_jax.evaluation.evaluate import compare_predictors
    from cdstraj_jax.evaluation.significance import format_comparison

    result = compare_predictors(
        args.a,
        args.b,
        args.data,
        args.split,
        resamples=args.resamples,
        bootstrap_seed=args.bootstrap_seed,
        level=args.level,
        ensemble=args.ensemble,
        **_prediction_kwargs(args),
    )
    print(strict_json(result) if args.json else format_comparison(result))


def cmd_predict(args):
    from cdstraj_jax.evaluation.predict import predict_run

    summary = predict_run(
        _run_or_ensemble(args),
        args.data,
        args.out,
        split=args.split,
        which=args.checkpoint,
        seed=args.seed,
        overwrite=args.overwrite,
        target_samples=args.target_samples,
        **_sampling_kwargs(args),
    )
    _show(args, summary)


def cmd_plot(args):
    from cdstraj_jax.viz import plot_run

    for path in plot_run(
        _run_or_ensemble(args),
        args.data,
        args.out,
        split=args.split,
        num=args.num,
        seed=args.seed,
        which=args.checkpoint,
        overwrite=args.overwrite,
        **_sampling_kwargs(args),
    ):
        print(path)


def cmd_demo(args):
    from cdstraj_jax.demo import run_demo

    run_demo(args.workdir, overwrite=args.overwrite, progress=not args.no_progress)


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


def _terminate(signum, frame):
    raise Terminated(128 + signum)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # A repair a reader makes (a dropped duplicate row, a speed taken from positions) is one
    # stderr line in the same form as an error.
    logging.basicConfig(format=f"cdstraj {args.command}: warning: %(message)s")
    # A terminated command cleans up as an interrupted one does (`train` checkpoints first:
    # it installs its own handler while it trains).
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        code = args.func(args)
    except KeyboardInterrupt:
        print(f"cdstraj {args.command}: interrupted", file=sys.stderr)
        return 130
    except Terminated as e:
        print(f"cdstraj {args.command}: terminated", file=sys.stderr)
        return e.code
    except InputError as e:
        print(f"cdstraj {args.command}: error: {e}", file=sys.stderr)
        return 2
    except FileExistsError as e:
        print(f"cdstraj {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a full disk, a permission: nothing is half-written (io.atomic_*)
        where = f"{e.filename}: " if e.filename else ""
        print(f"cdstraj {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except BrokenProcessPool:
        print(
            f"cdstraj {args.command}: error: a worker process died (out of memory?); "
            "nothing was written",
            file=sys.stderr,
        )
        return 1
    except TrainingDiverged as e:
        print(f"cdstraj {args.command}: error: {e}", file=sys.stderr)
        return 1
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    return code or 0


if __name__ == "__main__":
    sys.exit(main())
