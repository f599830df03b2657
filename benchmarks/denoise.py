"""Denoising benchmark: K-sample reverse diffusion with a fixed MLP noise estimator.

The network is fixed so results compare across implementations (see ``torch_denoise.py``)::

    ε_θ(x_t, t, c) = MLP(concat[x_t (F·2), sinusoidal step embedding (32), context (C)])
                     L hidden layers of width H with SiLU, then a linear map to F·2

Defaults F=25, C=128, H=256, L=3, T=100, K=20, exact DDPM (posterior variance).

The JAX implementation hoists everything that does not change across steps or samples out of
the scan: the first layer ``W₁ [x; e(t); c] + b₁`` is split into ``W_x x`` (per step and sample)
plus ``W_c c + b₁`` (once per batch element, shared by the K samples) plus ``W_e e(t)`` (a
``[T, H]`` table computed once). The per-step network cost drops by ``(32 + C)·H`` MACs per row.

Usage::

    python benchmarks/denoise.py --batch 32 --json
    python benchmarks/denoise.py --batch 256 --json --peer torch   # + the PyTorch loop, same run
    python benchmarks/denoise.py --sampler ddim --inference-steps 10 --json

``--sampler``, ``--inference-steps`` and ``--eta`` name a built-in sampler value
(``diffusion.sampler_from_name``; ``--method`` is the old spelling of ``--sampler``).

With ``--json`` it prints one JSON line per implementation run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from cdstraj_jax.diffusion import SAMPLER_NAMES, make_schedule, sample, sampler_from_name

EMBED_DIM = 32


# --------------------------------------------------------------------------------------------
# The fixed benchmark network.
# --------------------------------------------------------------------------------------------


def init_params(seed: int, *, future: int, context: int, hidden: int, layers: int) -> dict:
    """PyTorch-``nn.Linear``-style init (U(±1/√fan_in)), from NumPy so peers can share it."""
    rng = np.random.default_rng(seed)
    d_x, d_in = 2 * future, 2 * future + EMBED_DIM + context

    def linear(fan_in, fan_out):
        bound = 1.0 / math.sqrt(fan_in)
        w = rng.uniform(-bound, bound, (fan_in, fan_out)).astype(np.float32)
        b = rng.uniform(-bound, bound, (fan_out,)).astype(np.float32)
        return w, b

    w1, b1 = linear(d_in, hidden)
    hidden_layers = [linear(hidden, hidden) for _ in range(layers - 1)]
    w_out, b_out = linear(hidden, d_x)
    return {
        "w1": w1,  # rows: [x (F·2) | step embedding (32) | context (C)]
        "b1": b1,
        "hidden": hidden_layers,
        "w_out": w_out,
        "b_out": b_out,
    }


def step_embedding(t, dim: int = EMBED_DIM):
    """Sinusoidal embedding ``[sin(t f_i), cos(t f_i)]``, ``f_i = 10000^(−i/(dim/2))``."""
    half = dim // 2
    freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half, dtype=jnp.float32) / half)
    arg = jnp.asarray(t, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def _mlp_tail(params, h):
    h = jax.nn.silu(h)
    for w, b in params["hidden"]:
        h = jax.nn.silu(h @ w + b)
    return h @ params["w_out"] + params["b_out"]


def eps_naive(params, x, t, context):
    """The network as written: concat[x_t, e(t), c] through the MLP. ``x``: [B, F·2]."""
    e = jnp.broadcast_to(step_embedding(t), (x.shape[0], EMBED_DIM))
    h = jnp.concatenate([x, e, context], axis=-1) @ params["w1"] + params["b1"]
    return _mlp_tail(params, h)


def precompute(params, context, num_steps: int, pad_to: int = 16):
    """The hoisted part of the network, computed once outside the scan.

    Returns ``{"ctx": W_c c + b₁ [B, H], "steps": W_e e(t) for t < T [T, H], "w_out", "b_out"}``
    where the output layer is zero-padded to a multiple of ``pad_to`` columns (XLA's CPU GEMM is
    markedly slower for N = F·2 = 50 than for 64; the padded columns are sliced off).
    """
    d_x = params["w_out"].shape[1]
    w_e = params["w1"][d_x : d_x + EMBED_DIM]
    w_c = params["w1"][d_x + EMBED_DIM :]
    pad = -d_x % pad_to
    return {
        "ctx": context @ w_c + params["b1"],
        "steps": step_embedding(jnp.arange(num_steps)) @ w_e,
        "w_out": jnp.pad(params["w_out"], ((0, 0), (0, pad))),
        "b_out": jnp.pad(params["b_out"], (0, pad)),
    }


def eps_hoisted(params, x, t, cache):
    """Same function as :func:`eps_naive`; per step only ``W_x x_t`` is left of layer 1."""
    d_x = params["w_out"].shape[1]
    h = jax.nn.silu(x @ params["w1"][:d_x] + cache["ctx"] + cache["steps"][t])
    for w, b in params["hidden"]:
        h = jax.nn.silu(h @ w + b)
    return (h @ cache["w_out"] + cache["b_out"])[..., :d_x]


def flops_per_row_step(future, context, hidden, layers, *, hoisted):
    """Multiply-adds × 2 of one network evaluation for one row (one sample of one agent)."""
    d_x = 2 * future
    first_in = d_x if hoisted else d_x + EMBED_DIM + context
    macs = first_in * hidden + (layers - 1) * hidden * hidden + hidden * d_x
    return 2 * macs


# --------------------------------------------------------------------------------------------
# Measurement.
# --------------------------------------------------------------------------------------------


def make_peak(n: int = 2048, devices: int = 1):
    """A jitted ``n×n @ n×n`` fp32 matmul on each of ``devices`` host devices at once (the
    machine's matmul peak as the sampler sees it); returns ``(once, flop)``."""
    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n), np.float32))
    b = jnp.asarray(np.random.default_rng(1).standard_normal((n, n), np.float32))
    if devices <= 1:
        f = jax.jit(jnp.matmul)
    else:
        mesh = jax.sharding.Mesh(np.array(jax.devices()[:devices]), ("d",))
        P = jax.sharding.PartitionSpec
        a, b = jnp.tile(a, (devices, 1)), jnp.tile(b, (devices, 1))
        f = jax.jit(
            jax.shard_map(jnp.matmul, mesh=mesh, in_specs=(P("d"), P("d")), out_specs=P("d"))
        )
    f(a, b).block_until_ready()

    def once() -> float:
        t0 = time.perf_counter()
        f(a, b).block_until_ready()
        return time.perf_counter() - t0

    return once, max(devices, 1) * 2 * n**3


class ForeignLoad:
    """CPU share used by processes other than ``pid`` while a block runs (Linux ``/proc``).

    On a shared machine a timed run that overlaps someone else's job is discarded and redone;
    elsewhere (no ``/proc``) it reports 0 and nothing is discarded.
    """

    def __init__(self, pid: int):
        self.pid = pid
        self.ok = os.path.exists("/proc/stat") and os.path.isdir(f"/proc/{pid}/task")

    @staticmethod
    def _system():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return sum(v) - v[3] - v[4], sum(v)

    def _proc(self):
        total = 0
        for tid in os.listdir(f"/proc/{self.pid}/task"):
            try:
                with open(f"/proc/{self.pid}/task/{tid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            total += int(fields[11]) + int(fields[12])
        return total

    def __enter__(self):
        if self.ok:
            self._s0, self._p0 = self._system(), self._proc()
        return self

    def __exit__(self, *exc):
        self.share = 0.0
        if self.ok:
            (b1, t1), p1 = self._system(), self._proc()
            (b0, t0) = self._s0
            self.share = max(0.0, ((b1 - b0) - (p1 - self._p0)) / max(t1 - t0, 1))


def timed(once, pid: int, max_foreign: float, tries: int = 8) -> float:
    """One timed run; redone (up to ``tries`` times) while others' CPU share > ``max_foreign``.

    Runs shorter than 50 ms are not filtered (the kernel's CPU clock ticks at 10 ms); their
    best-of-repeats is robust on its own.
    """
    seconds = math.inf
    for _ in range(tries):
        with ForeignLoad(pid) as load:
            seconds = once()
        if seconds < 0.05 or load.share <= max_foreign:
            return seconds
    return seconds


def configure_host_devices(n: int) -> None:
    """Expose the CPU as ``n`` XLA devices (call before JAX initialises its backend).

    XLA's CPU runtime runs elementwise fusions on one thread and only parallelises inside
    GEMMs; with ``n`` host devices and the K samples split across them (see :func:`build`),
    every op of a step runs on all cores.
    """
    if n > 1:
        flag = f"--xla_force_host_platform_device_count={n}"
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()


def build(args):
    """The jitted sampler ``run(params, context, key) -> [K, B, F·2]`` for ``args``.

    With ``args.devices > 1`` the K samples are split evenly over the host devices with
    ``shard_map``; device ``i`` draws its ``K / devices`` samples from ``fold_in(key, i)``.
    """
    sched = make_schedule("linear", args.steps)
    sampler = make_sampler(args)
    hoisted = not args.naive

    def run_local(params, context, key, num_samples):
        if hoisted:
            eps_fn = jax.tree_util.Partial(eps_hoisted, params)
            prep = jax.tree_util.Partial(
                precompute, params, num_steps=args.steps, pad_to=args.pad_to
            )
        else:
            eps_fn, prep = jax.tree_util.Partial(eps_naive, params), None
        return sample(
            eps_fn,
            sched,
            key,
            (context.shape[0], 2 * args.future),
            num_samples=num_samples,
            context=context,
            sampler=sampler,
            prepare_fn=prep,
            unroll=args.unroll,
            predraw_noise=args.predraw == "yes",
        )

    if args.devices <= 1:
        return jax.jit(lambda params, context, key: run_local(params, context, key, args.samples))

    devices = jax.devices()
    if len(devices) < args.devices:
        raise SystemExit(
            f"--devices {args.devices}: JAX sees {len(devices)} device(s); "
            "configure_host_devices() must run before JAX is first used"
        )
    if args.samples % args.devices:
        raise SystemExit(f"--samples {args.samples} is not divisible by --devices {args.devices}")
    mesh = jax.sharding.Mesh(np.array(devices[: args.devices]), ("d",))
    P = jax.sharding.PartitionSpec
    per_device = args.samples // args.devices

    def shard(params, context, key):
        key = jax.random.fold_in(key, jax.lax.axis_index("d"))
        return run_local(params, context, key, per_device)

    return jax.jit(jax.shard_map(shard, mesh=mesh, in_specs=(P(), P(), P()), out_specs=P("d")))


def make_sampler(args):
    """The sampler value of ``--sampler``, ``--inference-steps`` and ``--eta`` (trailing
    spacing).

    Raises:
        SystemExit: an unknown sampler, η given to DDPM, or a bad step count.
    """
    try:
        sampler = sampler_from_name(args.sampler, steps=args.inference_steps, eta=args.eta)
        sampler.timesteps(args.steps)
    except ValueError as e:
        raise SystemExit(f"--sampler {args.sampler}: {e}") from None
    return sampler


def make_runner(args):
    """Build and compile the JAX sampler for ``args``; return ``(once, compile_seconds)``."""
    params = jax.tree_util.tree_map(
        jnp.asarray,
        init_params(
            0, future=args.future, context=args.context, hidden=args.hidden, layers=args.layers
        ),
    )
    context = jnp.asarray(
        np.random.default_rng(2).standard_normal((args.batch, args.context), np.float32)
    )
    run = build(args)
    key = jax.random.key(args.seed, impl=args.prng)
    t0 = time.perf_counter()
    out = run(params, context, key).block_until_ready()
    compile_s = time.perf_counter() - t0
    assert out.shape == (args.samples, args.batch, 2 * args.future), out.shape
    assert bool(jnp.all(jnp.isfinite(out)))
    counter = iter(range(1, 1 << 30))

    def once() -> float:
        k = jax.random.fold_in(key, next(counter))
        t0 = time.perf_counter()
        run(params, context, k).block_until_ready()
        return time.perf_counter() - t0

    return once, compile_s


def result(args, times, compile_s, peak) -> dict:
    best = min(times)
    steps = args.steps if args.inference_steps is None else args.inference_steps
    rows = args.samples * args.batch
    per_row = dict(future=args.future, context=args.context, hidden=args.hidden, layers=args.layers)
    naive = flops_per_row_step(**per_row, hoisted=False) * rows * steps
    hoisted = flops_per_row_step(**per_row, hoisted=True) * rows * steps
    # One-off hoisted work: W_c c for the batch and W_e e(t) for the T steps.
    once = 2 * args.hidden * (args.batch * args.context + args.steps * EMBED_DIM)
    done = naive if args.naive else hoisted + once
    res = {
        "impl": "jax" + ("-naive" if args.naive else ""),
        "batch": args.batch,
        "samples": args.samples,
        "steps": steps,
        "method": args.sampler,
        "seconds": best,
        "median_seconds": float(np.median(times)),
        "compile_seconds": compile_s,
        "trajectories_per_s": rows / best,
        "gflop": done / 1e9,
        "gflop_per_s": done / best / 1e9,
        "peak_gflop_per_s": peak,
        "fraction_of_peak": done / best / 1e9 / peak,
        "gflop_naive": naive / 1e9,
        "hoist_saved_gflop": 0.0 if args.naive else (naive - hoisted - once) / 1e9,
        "hoist_saved_fraction": 0.0 if args.naive else (naive - hoisted - once) / naive,
        "devices": args.devices,
        "prng": args.prng,
        "jax": jax.__version__,
    }
    if args.sampler == "ddim":
        res["eta"] = args.eta
    return res


def _peer_command(args) -> list[str]:
    peer = os.path.join(os.path.dirname(os.path.abspath(__file__)), "torch_denoise.py")
    flags = [
        f"--batch={args.batch}",
        f"--samples={args.samples}",
        f"--steps={args.steps}",
        f"--future={args.future}",
        f"--context={args.context}",
        f"--hidden={args.hidden}",
        f"--layers={args.layers}",
        f"--method={args.sampler}",  # the peer's flag
        f"--eta={args.eta}",
    ]
    if args.inference_steps is not None:
        flags.append(f"--inference-steps={args.inference_steps}")
    return [sys.executable, peer, *flags, "--serve"]


def bench(args) -> list[dict]:
    """Time JAX (and the peer, alternating run by run so both see the same machine)."""
    once, compile_s = make_runner(args)
    peer = None
    if args.peer == "torch":
        peer = subprocess.Popen(
            _peer_command(args), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        line = peer.stdout.readline().strip()
        if line != "ready":
            peer.wait()
            print(f"torch peer unavailable: {line}", file=sys.stderr)
            peer = None

    def peer_once() -> float:
        peer.stdin.write("run\n")
        peer.stdin.flush()
        return float(peer.stdout.readline())

    # The peak matmul is timed in the same rounds, so it sees the same machine as the runs; with
    # several host devices both layouts (one 2-thread matmul, one matmul per device) are timed
    # and the faster counts.
    peaks = [make_peak(devices=d) for d in sorted({1, args.devices})]
    jax_times, peer_times, peak_gflops = [], [], []
    for _ in range(args.repeats):
        for peak_once, flop in peaks:
            peak_gflops.append(flop / timed(peak_once, os.getpid(), args.max_foreign) / 1e9)
        jax_times.append(timed(once, os.getpid(), args.max_foreign))
        if peer is not None:
            peer_times.append(timed(peer_once, peer.pid, args.max_foreign))
    out = [result(args, jax_times, compile_s, max(peak_gflops))]
    if peer is not None:
        peer.stdin.write("report " + json.dumps(peer_times) + "\n")
        peer.stdin.flush()
        out.append(json.loads(peer.stdout.readline()))
        peer.stdin.close()
        peer.wait()
        out.append({"speedup_vs_torch": out[1]["seconds"] / out[0]["seconds"]})
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=32, help="agents B (default 32)")
    p.add_argument("--samples", type=int, default=20, help="K samples per agent (20)")
    p.add_argument("--steps", type=int, default=100, help="diffusion steps T (100)")
    p.add_argument("--future", type=int, default=25, help="future steps F (25)")
    p.add_argument("--context", type=int, default=128, help="context width C (128)")
    p.add_argument("--hidden", type=int, default=256, help="hidden width H (256)")
    p.add_argument("--layers", type=int, default=3, help="hidden layers L (3)")
    p.add_argument(
        "--sampler",
        "--method",
        default="ddpm",
        choices=SAMPLER_NAMES,
        help="reverse sampler (ddpm; --method: the old spelling)",
    )
    p.add_argument("--inference-steps", type=int, default=None, help="strided steps (DDIM)")
    p.add_argument("--eta", type=float, default=0.0, help="DDIM eta (0)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs after compile (5)")
    p.add_argument("--json", action="store_true", help="print one JSON line per run")
    p.add_argument("--naive", action="store_true", help="no hoisting (the network as written)")
    p.add_argument("--unroll", type=int, default=1, help="lax.scan unroll factor (1)")
    p.add_argument("--prng", default="threefry2x32", help="jax.random.key impl")
    p.add_argument(
        "--predraw",
        choices=["yes", "no"],
        default="no",
        help="draw all steps' noise before the scan (no)",
    )
    p.add_argument("--pad-to", type=int, default=16, help="pad the output layer's width (16)")
    p.add_argument(
        "--devices",
        type=int,
        default=0,
        help="XLA host devices, K samples split over them (0: one per core)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--peer",
        choices=["torch"],
        default=None,
        help="also time benchmarks/torch_denoise.py, alternating run by run",
    )
    p.add_argument(
        "--max-foreign",
        type=float,
        default=0.03,
        help="redo a run (>= 50 ms) while other processes use more than this CPU share (0.03)",
    )
    return p.parse_args(argv)


def _print(res: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(res), flush=True)
        return
    if "speedup_vs_torch" in res:
        print(f"{'':>12}  JAX is {res['speedup_vs_torch']:.2f}x the PyTorch loop", flush=True)
        return
    print(
        f"{res['impl']:>12}  B={res['batch']:<4} K={res['samples']} steps={res['steps']:<4} "
        f"{res['method']:<5} {res['seconds'] * 1e3:9.2f} ms  "
        f"{res['trajectories_per_s']:10.0f} traj/s  {res['gflop_per_s']:6.1f} GFLOP/s "
        f"({100 * res['fraction_of_peak']:.0f}% of {res['peak_gflop_per_s']:.0f})"
        + (
            f"  hoisting saves {res['hoist_saved_gflop']:.2f} GFLOP "
            f"({100 * res['hoist_saved_fraction']:.1f}%)"
            if res.get("hoist_saved_gflop")
            else ""
        ),
        flush=True,
    )


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.devices == 0:
        n = os.cpu_count() or 1
        args.devices = n if args.samples % n == 0 else 1
    configure_host_devices(args.devices)
    for res in bench(args):
        _print(res, args.json)


if __name__ == "__main__":
    main()
