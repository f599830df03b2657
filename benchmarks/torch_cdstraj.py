"""Optional PyTorch peer of the whole CDSTraj network, for ``benchmarks/model_speed.py``.

The peer itself, the network of ``cdstraj_jax.models`` written the way the PyTorch models of
the STDAN lineage write it, is the package ``benchmarks/torch_peer/`` (its docstring says how);
this script is its command line, ``--check`` (:func:`compare` against the JAX model) and
``--serve`` (the timing protocol of ``model_speed.py``), and keeps the package's names
importable from here (``from torch_cdstraj import jax_flat_params``,
``tests/helpers.load_script("torch_cdstraj")``).

Install the CPU build with ``pip install torch==2.13.0``. Without torch it prints why and exits
with status 0 (``--json``: a JSON line with ``"skipped"``).

Usage::

    python benchmarks/torch_cdstraj.py --check [--config configs/ngsim.py] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from torch_peer._torch import torch  # noqa: E402
from torch_peer.jax_bridge import compare, jax_flat_params, jax_noise, load_jax_params  # noqa: E402
from torch_peer.layers import (  # noqa: E402
    check_supported,
    schedule_arrays,
    sinusoidal,
    step_coeffs,
)
from torch_peer.network import TorchCDSTraj  # noqa: E402
from torch_peer.timing import Runner, count_flops, make_peak, parse_case, serve  # noqa: E402
from torch_peer.training import (  # noqa: E402
    make_optimizer,
    nll_stage_loss,
    param_count,
    to_torch_batch,
    train_step,
)

IMPLS = ("torch-eager", "torch-compile")

__all__ = [
    "IMPLS",
    "Runner",
    "TorchCDSTraj",
    "check",
    "check_supported",
    "compare",
    "count_flops",
    "jax_flat_params",
    "jax_noise",
    "load_jax_params",
    "main",
    "make_optimizer",
    "make_peak",
    "nll_stage_loss",
    "param_count",
    "parse_args",
    "parse_case",
    "schedule_arrays",
    "serve",
    "sinusoidal",
    "step_coeffs",
    "to_torch_batch",
    "train_step",
]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/ngsim.py")
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--check", action="store_true", help="compare with the JAX model")
    p.add_argument("--batch", type=int, default=8, help="--check: batch size (8)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--serve", action="store_true", help="the timing protocol of model_speed.py")
    p.add_argument(
        "--data",
        help="--check: a sample directory (default: the bundled SUMO scenes); "
        "--serve: the .npz of parameters and batches",
    )
    return p.parse_args(argv)


def check(args) -> dict:
    """:func:`compare` on ``--batch`` training windows of ``--data`` (a sample directory; default
    the bundled SUMO scenes), under the config's sampler and exact DDPM."""
    import jax
    from train_step import benchmark_config, bundled_samples

    from cdstraj_jax.data.sample_dataset import SampleDataset
    from cdstraj_jax.models import cdstraj

    cfg = benchmark_config(args.config, args.set, args.batch)
    params = cdstraj.init(jax.random.key(0), cfg)
    if args.data:
        batch = next(SampleDataset(args.data).batches("train", args.batch, seed=0))
    else:
        with bundled_samples(cfg) as ds:
            batch = next(ds.batches("train", args.batch, seed=0))
    out = {}
    dc = cfg.diffusion
    for method, steps in ((dc.sampler, dc.sampler_steps), ("ddpm", dc.num_steps)):
        out[f"{method}{steps}"] = compare(
            cfg,
            params,
            batch,
            jax.random.key(1),
            method=method,
            steps=steps,
            grads=method == cfg.diffusion.sampler,
        )
    return out


def main(argv=None) -> None:
    args = parse_args(argv)
    if torch is None:
        msg = "torch is not installed; skipping the PyTorch peer (pip install torch==2.13.0)"
        print(json.dumps({"skipped": msg}) if args.json or args.serve else msg, flush=True)
        return
    if args.serve:
        serve(args)
    elif args.check:
        res = check(args)
        print(json.dumps(res) if args.json else json.dumps(res, indent=1))
    else:
        raise SystemExit("nothing to do: --check or --serve (see benchmarks/model_speed.py)")


if __name__ == "__main__":
    main()
