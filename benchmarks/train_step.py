"""Training and inference throughput of a config on this machine.

Usage:
    python benchmarks/train_step.py [--config configs/ngsim.py] [--batch 64]
        [--infer-batch 256] [--steps 20] [--ensemble 3] [--json]

Batches come from the bundled SUMO data windowed with the config's data section. Reports the
compile time, training samples/s (one jitted, donated step of the NLL stage, the more
expensive one) and inference samples/s (``predict`` with the config's K units and sampler).
With ``--ensemble E`` it also times an ensemble of E models of the config (independently
initialised) on the inference batch, through
:func:`cdstraj_jax.evaluation.ensemble.predict_members` (what ``cdstraj evaluate --ensemble``
runs) with each strategy: one jitted ``vmap`` over their stacked parameters, and a
``lax.map`` over them in one program; and, for reference, E ``predict`` calls in a loop. It
prints which strategy this backend runs by default.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import time

import jax
import numpy as np

from cdstraj_jax import diffusion
from cdstraj_jax.config import Config, load_config, override
from cdstraj_jax.data.bundled import SUMO_HIGHWAY, bundled_tracks_path
from cdstraj_jax.data.dataset import SampleDataset
from cdstraj_jax.data.pipeline import make_windows
from cdstraj_jax.evaluation import ensemble as ens
from cdstraj_jax.models import cdstraj as model
from cdstraj_jax.training import loop


def benchmark_config(path: str | None, sets: list[str], batch: int) -> Config:
    """``path``'s config (``None``: ``Config()``, the paper's sizes) with the ``--set``
    overrides ``sets`` and ``batch`` samples per training step."""
    cfg = load_config(path, sets) if path else override(Config(), sets)
    return override(cfg, {"train.batch_size": str(batch)})


def config_sampler(cfg: Config, name: str, steps: int | None):
    """The sampler ``name`` (``diffusion.SAMPLER_NAMES``) visiting ``steps`` steps (``None``:
    every one) with the rest of ``cfg``'s sampling options: ``diffusion.eta`` for DDIM and
    ``diffusion.timestep_spacing``. What a benchmark case such as ``predict-b32-ddim10`` runs
    (``models.default_sampler(cfg)`` is the config's own sampler)."""
    dc = cfg.diffusion
    return diffusion.sampler_from_name(
        name,
        steps=steps,
        eta=dc.eta if name == "ddim" else 0.0,
        spacing=dc.timestep_spacing or "trailing",
    )


@contextlib.contextmanager
def bundled_samples(cfg: Config):
    """The bundled SUMO tracks windowed with ``cfg``'s data section, a ``t0`` every 10 base
    frames, as a :class:`SampleDataset` in a temporary directory (removed on exit).

    The scenes are split by the hashed fractions: a config's ``data.split_scenes`` (as in
    ``configs/ngsim.py``) names its own dataset's scenes, not the SUMO ones, and a throughput
    benchmark needs only batches of the right shape.
    """
    with tempfile.TemporaryDirectory() as tmp:
        data = override(cfg, ["data.t0_stride=10", "data.split_scenes=null"]).data
        make_windows(bundled_tracks_path(SUMO_HIGHWAY), os.path.join(tmp, "s"), data)
        yield SampleDataset(os.path.join(tmp, "s"))


def _best_of(fn, repeats: int = 3) -> float:
    """The fastest of ``repeats`` calls of ``fn`` (its result blocked on), seconds."""
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(i))
        times.append(time.perf_counter() - t0)
    return min(times)


def time_ensemble(cfg: Config, batch: dict, members: int, key: jax.Array) -> dict:
    """Seconds to predict ``batch`` with ``members`` models: with each of
    :data:`~cdstraj_jax.evaluation.ensemble.STRATEGIES` (vmapped together, mapped in sequence
    in one program), and one ``predict`` call per member. All of them draw each member's units
    with the same keys and the config's sampling, so they compute the same predictions.
    """
    params = [model.init(jax.random.key(100 + e), cfg) for e in range(members)]
    stacked = ens.stack(params, [f"init-{e}" for e in range(members)])
    sampling = model.default_sampling(cfg)
    result = {"ensemble_members": members, "ensemble_default": ens.default_strategy()}
    for strategy in ens.STRATEGIES:

        def run(i, strategy=strategy):
            k = jax.random.fold_in(key, i)
            return ens.predict_members(stacked, batch, k, strategy=strategy, **sampling).mu

        t0 = time.perf_counter()
        jax.block_until_ready(run(0))
        result[f"ensemble_{strategy}_compile_s"] = time.perf_counter() - t0
        best = _best_of(run)
        result[f"ensemble_{strategy}_s"] = best
        result[f"ensemble_{strategy}_samples_per_s"] = len(batch["hist"]) / best
    result["ensemble_loop_s"] = _best_of(
        lambda i: [
            model.predict(p, batch, jax.random.fold_in(key, i), **sampling).mu for p in params
        ]
    )
    return result


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", help="config file (default: Config(), the paper's sizes)")
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--infer-batch", type=int, default=256)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--ensemble", type=int, default=0, help="also time an ensemble of E models")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    cfg = benchmark_config(args.config, args.set, args.batch)
    with bundled_samples(cfg) as ds:
        _, train_batch = next(loop.train_batch(ds, cfg, 0))
        infer_batch = next(ds.batches("train", args.infer_batch, seed=0))
    opt, mesh, steps = loop.compiled_steps(cfg, 1000, tuple(jax.devices()))
    state = loop.init_state(cfg, opt)
    state = jax.device_put(state, jax.devices()[0])
    batch = loop._device_batch(train_batch, mesh)
    key = jax.random.key(0)
    t0 = time.perf_counter()
    state, m = steps["nll"](state, batch, key)
    jax.block_until_ready(m)
    compile_train = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(args.steps):
        state, m = steps["nll"](state, batch, key)
    jax.block_until_ready(m)
    train_s = (time.perf_counter() - t0) / args.steps
    sampling = model.default_sampling(cfg)  # the config's schedule, sampler and K units
    t0 = time.perf_counter()
    out = model.predict(state.params, infer_batch, key, **sampling)
    jax.block_until_ready(out.mu)
    compile_infer = time.perf_counter() - t0
    infer_s = _best_of(
        lambda i: (
            model.predict(state.params, infer_batch, jax.random.fold_in(key, i), **sampling).mu
        )
    )
    result = {
        "config": cfg.name,
        "params": model.param_count(state.params),
        "devices": len(jax.devices()),
        "train_batch": args.batch,
        "train_step_s": train_s,
        "train_samples_per_s": args.batch / train_s,
        "train_compile_s": compile_train,
        "infer_batch": args.infer_batch,
        "infer_units": cfg.diffusion.num_units,
        "infer_sampler": f"{cfg.diffusion.sampler}-{cfg.diffusion.sampler_steps}",
        "infer_s": infer_s,
        "infer_samples_per_s": args.infer_batch / infer_s,
        "infer_compile_s": compile_infer,
        "loss": float(np.asarray(m["loss"])),
    }
    if args.ensemble > 1:
        result.update(time_ensemble(cfg, infer_batch, args.ensemble, key))
    if args.json:
        print(json.dumps(result))
    else:
        w = max(map(len, result))
        for k, v in result.items():
            print(f"{k:>{w}}: {v:.4g}" if isinstance(v, float) else f"{k:>{w}}: {v}")


if __name__ == "__main__":
    main()
