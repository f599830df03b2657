"""The ``cdstraj`` commands: each turns its parsed arguments into one library call and prints
what it returns.

:mod:`cdstraj_jax.cli_parser` defines the arguments and points each subcommand at its
``cmd_*`` function here; :func:`cdstraj_jax.cli.main` runs it and turns errors into one line.
Every library import is inside a command, so parsing imports no JAX.
"""

from __future__ import annotations

import signal
import sys

from cdstraj_jax.errors import InputError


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


def _sampling_kwargs(args) -> dict:
    """The sampler value and ``K`` that the sampling flags ask for (the sampling group of
    :mod:`cdstraj_jax.cli_parser`): ``None`` for what the run's own config should decide."""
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


def _prediction_kwargs(args) -> dict:
    """How ``evaluate`` and ``compare`` predict with a run (their prediction flags in
    :mod:`cdstraj_jax.cli_parser`)."""
    return {
        "which": args.checkpoint,
        "seed": args.seed,
        "point": args.point,
        **_sampling_kwargs(args),
    }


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
        tracks=args.tracks,
        **_sampling_kwargs(args),
    ):
        print(path)


def cmd_demo(args):
    from cdstraj_jax.demo import run_demo

    run_demo(args.workdir, overwrite=args.overwrite, progress=not args.no_progress)
