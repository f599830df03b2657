"""The input pipeline against the train step: can the loader keep the step fed?

Usage:
    python benchmarks/input_pipeline.py --data out/scale-bench/45min/samples \\
        [--config configs/ngsim.py] [--batch 64] [--batches 400] [--steps 30] [--json]

Measures, on one sample directory (the full-size set, say):

* the loader alone: training batches per second of ``SampleDataset.batches`` (shuffled,
  interleaved), with the mirror augmentation of ``loop.train_batch``, prefetch off and on;
* the NLL-stage train step of ``--config`` at ``--batch`` on those batches: steps per second
  (what the loop consumes);
* their ratio (the loader must be well ahead of the step), and how many distinct scenes and
  vehicles a batch holds (the shuffle's mixing).

Prints one JSON object with ``--json``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np

from cdstraj_jax.config import load_config, override
from cdstraj_jax.data.dataset import SampleDataset


def loader_rate(batches, n: int) -> tuple[float, list[dict]]:
    """Batches per second over ``n`` batches of an iterator (after its first), and the
    batches' mixing statistics."""
    next(batches)  # the first batch opens the first shards
    t0 = time.perf_counter()
    mixing = []
    for batch in itertools.islice(batches, n):
        m = batch["sample_mask"]
        scenes = batch["scene"][m]
        mixing.append(
            {
                "scenes": len(set(scenes.tolist())),
                "vehicles": len(
                    set(zip(scenes.tolist(), batch["agent_id"][m].tolist(), strict=True))
                ),
            }
        )
    return len(mixing) / (time.perf_counter() - t0), mixing


def step_rate(ds, cfg, steps: int) -> tuple[float, float]:
    """Train steps per second (NLL stage) and the first step's compile seconds."""
    import jax

    from cdstraj_jax.training import loop

    devices = tuple(jax.devices())
    opt, mesh, fns = loop.compiled_steps(cfg, 1000, devices)
    state = loop.place(loop.init_state(cfg, opt), devices)  # as the loop holds it
    batches = [
        loop._device_batch(b, mesh) for _, b in itertools.islice(loop.train_batch(ds, cfg, 0), 4)
    ]
    key = jax.random.key(0)
    t0 = time.perf_counter()
    state, m = fns["nll"](state, batches[0], key)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(steps):
        state, m = fns["nll"](state, batches[i % len(batches)], key)
    jax.block_until_ready(m)
    return steps / (time.perf_counter() - t0), compile_s


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="a sample directory (cdstraj windows)")
    p.add_argument("--config", default="configs/ngsim.py")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--batches", type=int, default=400, help="loader batches to time")
    p.add_argument("--steps", type=int, default=30, help="train steps to time")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    cfg = override(load_config(args.config), {"train.batch_size": str(args.batch)})
    ds = SampleDataset(args.data)
    cfg = override(cfg, {"data.split_scenes": "null"})
    result = {
        "data": args.data,
        "train_samples": ds.num_samples("train"),
        "train_shards": len(ds.manifest["splits"]["train"]["shards"]),
        "batch": args.batch,
    }
    from cdstraj_jax.training import loop

    bs = args.batch
    for prefetch in (0, 2):
        raw = iter(ds.batches("train", bs, seed=0, epoch=0, prefetch=prefetch))
        result[f"loader_batches_per_s_prefetch{prefetch}"] = round(
            loader_rate(raw, args.batches)[0], 1
        )
    train = (b for _, b in loop.train_batch(ds, cfg, 0))
    rate, mixing = loader_rate(train, args.batches)
    result["train_batch_per_s"] = round(rate, 1)  # the loop's input: loader + mirroring
    result["scenes_per_batch"] = {
        "mean": float(np.mean([m["scenes"] for m in mixing])),
        "min": int(min(m["scenes"] for m in mixing)),
    }
    result["vehicles_per_batch"] = {
        "mean": float(np.mean([m["vehicles"] for m in mixing])),
        "min": int(min(m["vehicles"] for m in mixing)),
    }
    steps, compile_s = step_rate(ds, cfg, args.steps)
    result["train_steps_per_s"] = round(steps, 2)
    result["train_compile_s"] = round(compile_s, 1)
    result["loader_over_step"] = round(result["train_batch_per_s"] / steps, 1)
    import jax

    result["device"] = str(jax.devices()[0].device_kind)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>34}: {v}")


if __name__ == "__main__":
    main()
