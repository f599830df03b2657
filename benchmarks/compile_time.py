"""Where a config's train-step compile time goes: forward, gradient, optimizer, whole step.

Usage:
    python benchmarks/compile_time.py [--config configs/demo.py] [--set KEY=VALUE ...]
        [--batch 16] [--xla-opt-level 0] [--classic-emitters] [--json]

Each piece is lowered and compiled on its own with ``jax.jit(...).lower(...).compile()``, with
no persistent compilation cache, on one batch of the bundled SUMO data windowed with the
config's data section:

- ``forward``: the NLL-stage loss (the network's training forward pass with the ε-loss and
  the units sampled for Ω);
- ``gradient``: ``jax.grad`` of it;
- ``optimizer``: the optax update and ``apply_updates`` alone, on zero gradients;
- ``step``: the real train step of :func:`cdstraj_jax.training.loop.make_train_step` (gradient
  + optimizer + moving average when ``train.ema_decay`` is set), donated.

For each: seconds to trace and lower, seconds to compile, and the compiled HLO's instruction
and ``while`` counts. ``--xla-opt-level 0 --classic-emitters`` compiles as the tests do
(``tests/conftest.py``): LLVM's optimisation off, and XLA's classic elemental CPU emitters in
place of its MLIR fusion emitters (``--xla_cpu_use_fusion_emitters=false``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", help="config file (default: Config(), the paper's sizes)")
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--batch", type=int, default=16)
    p.add_argument(
        "--xla-opt-level",
        type=int,
        choices=(0, 1, 2, 3),
        help="XLA's backend optimisation level (default: XLA's own)",
    )
    p.add_argument(
        "--classic-emitters",
        action="store_true",
        help="XLA's classic CPU emitters instead of its MLIR fusion emitters (as the tests)",
    )
    p.add_argument("--json", action="store_true")
    return p.parse_args(argv)


def hlo_counts(compiled) -> tuple[int, int]:
    """``(instructions, while loops)`` of a compiled executable's HLO text."""
    text = compiled.as_text()
    lines = [x for x in text.splitlines() if " = " in x and not x.lstrip().startswith("//")]
    return len(lines), sum(" while(" in x for x in lines)


def main(argv=None):
    args = parse_args(argv)
    flags = []
    if args.xla_opt_level is not None:
        flags.append(f"--xla_backend_optimization_level={args.xla_opt_level}")
    if args.classic_emitters:
        flags.append("--xla_cpu_use_fusion_emitters=false")
    if flags:
        os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *flags]).strip()
    os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)  # every compile is measured cold

    import jax
    import optax
    from train_step import benchmark_config, bundled_samples

    from cdstraj_jax.models import cdstraj as model
    from cdstraj_jax.training import loop

    cfg = benchmark_config(args.config, args.set, args.batch)
    with bundled_samples(cfg) as ds:
        _, batch = next(loop.train_batch(ds, cfg, 0))
    batch = loop._device_batch(batch, None)
    optimizer = loop.make_optimizer(cfg, 1000)
    state = loop.init_state(cfg, optimizer)
    key = jax.random.key(0)
    loss_fn = loop.make_loss_fn(cfg, "nll")
    sampling = model.default_sampling(cfg, train=True)  # as the train step samples its units

    def forward(params, batch, key):
        return loss_fn(model.apply(params, batch, key=key, train=True, **sampling), batch)[0]

    def gradient(params, batch, key):
        return jax.grad(forward)(params, batch, key)

    def update(grads, opt_state, params):
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    zeros = jax.tree.map(jax.numpy.zeros_like, state.params)
    pieces = {
        "forward": (jax.jit(forward), (state.params, batch, key)),
        "gradient": (jax.jit(gradient), (state.params, batch, key)),
        "optimizer": (jax.jit(update), (zeros, state.opt_state, state.params)),
        "step": (loop.make_train_step(cfg, optimizer, "nll"), (state, batch, key)),
    }
    rows = []
    for name, (fn, fn_args) in pieces.items():
        t0 = time.perf_counter()
        lowered = fn.lower(*fn_args)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        n_instr, n_while = hlo_counts(compiled)
        rows.append(
            {
                "piece": name,
                "lower_s": t1 - t0,
                "compile_s": t2 - t1,
                "hlo_instructions": n_instr,
                "while_loops": n_while,
            }
        )
    meta = {
        "config": cfg.name,
        "params": model.param_count(state.params),
        "param_leaves": len(jax.tree.leaves(state.params)),
        "batch": args.batch,
        "xla_opt_level": args.xla_opt_level,
        "classic_emitters": args.classic_emitters,
        "jax": jax.__version__,
    }
    if args.json:
        print(json.dumps({**meta, "pieces": rows}))
        return
    print(", ".join(f"{k} {v}" for k, v in meta.items()))
    print(f"{'piece':>10} {'lower (s)':>10} {'compile (s)':>12} {'HLO instr.':>11} {'whiles':>7}")
    for r in rows:
        print(
            f"{r['piece']:>10} {r['lower_s']:>10.1f} {r['compile_s']:>12.1f} "
            f"{r['hlo_instructions']:>11} {r['while_loops']:>7}"
        )


if __name__ == "__main__":
    sys.exit(main())
