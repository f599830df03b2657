"""The whole model against its PyTorch peer: train step and K-sample prediction, side by side.

Times, in one run and on the same batches and weights, this project's NLL-stage train step and
``predict`` against :mod:`torch_cdstraj` (the same network in PyTorch, the STDAN-lineage way)
eager and under ``torch.compile``:

* ``train-b64``, ``train-b256``: one NLL-stage train step (forward, the ε-loss, the units with
  ``diffusion.train_units``, backward, global-norm clip, AdamW) on a training batch;
* ``predict-b{1,32,256}-{ddim10,ddpm100}``: prediction with K = ``diffusion.num_units`` units
  per neighbour under DDIM-10 (η = 0) and exact DDPM over all 100 steps.

The torch peer runs in a second process (``torch_cdstraj.py --serve``, started here) and the
implementations alternate run by run, so that all of them see the same machine; a run of at
least 50 ms during which other processes used more than ``--max-foreign`` of the CPU is redone
(``denoise.ForeignLoad``). ``seconds`` is the best of ``--repeats`` runs after compiling and a
warm-up; ``compile_seconds`` is the first call(s) (JAX: the first call, compile included;
torch eager: one warm-up call; ``torch.compile``: two calls, the first compiles); ``gflop`` is
the executed matmul work, 2 × multiply-adds (JAX: counted from the jaxpr, scans times their
length and the model's data-dependent loops by the chunks the batch makes it run, since XLA's
cost analysis counts a loop body once; torch: ``torch.utils.flop_counter``, with ``nn.LSTM``'s
oneDNN kernel counted by its shapes); ``peak_gflop_per_s`` is a 2048×2048 fp32 matmul of the
same library timed in the same rounds; ``fraction_of_peak = gflop / seconds / peak``.

Usage::

    python benchmarks/model_speed.py --config configs/ngsim.py --data SAMPLES --json

``--data`` is a sample directory (``cdstraj windows``); without it, the bundled SUMO scenes.
``--impls jax`` times this project alone (torch is optional; without it only the JAX lines are
printed, and one ``{"skipped": ...}`` line). ``--devices 2`` runs the JAX train cases on two
XLA host devices, data-parallel as ``cdstraj train`` runs there (the JSON's ``devices``), with
the peak the faster of one matmul and one per device at once.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import jax
import jax.extend.core
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from denoise import configure_host_devices, make_peak, timed  # noqa: E402
from train_step import benchmark_config, bundled_samples, config_sampler  # noqa: E402

from cdstraj_jax.data.dataset import SampleDataset  # noqa: E402
from cdstraj_jax.models import cdstraj as model  # noqa: E402
from cdstraj_jax.models import geometry  # noqa: E402
from cdstraj_jax.training import loop  # noqa: E402

CASES = (
    "train-b64",
    "train-b256",
    "predict-b1-ddim10",
    "predict-b32-ddim10",
    "predict-b256-ddim10",
    "predict-b1-ddpm100",
    "predict-b32-ddpm100",
    "predict-b256-ddpm100",
)
IMPLS = ("jax", "torch-eager", "torch-compile")


def parse_case(case: str) -> dict:
    """``train-b64`` → kind, batch; ``predict-b32-ddim10`` → also method and steps."""
    parts = case.split("-")
    out = {"kind": parts[0], "batch": int(parts[1][1:])}
    if out["kind"] == "predict":
        method = parts[2].rstrip("0123456789")
        out.update(method=method, steps=int(parts[2][len(method) :]))
    return out


# --------------------------------------------------------------------------------------------
# FLOPs of a JAX function: its dot_generals, scans counted times their length.
# --------------------------------------------------------------------------------------------


def _sub_jaxprs(value):
    if isinstance(value, jax.extend.core.ClosedJaxpr):
        return [value.jaxpr]
    if isinstance(value, jax.extend.core.Jaxpr):
        return [value]
    if isinstance(value, (tuple, list)):
        return [j for v in value for j in _sub_jaxprs(v)]
    return []


def _flops(jaxpr, trips: dict, skip_cond: bool = False) -> int:
    total = 0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (lc, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval.shape
            contracted = math.prod(lhs[d] for d in lc)
            total += 2 * math.prod(eqn.outvars[0].aval.shape) * contracted
        elif name == "while":
            total += trips["while"] * _flops(eqn.params["body_jaxpr"].jaxpr, trips)
        elif name == "cond":
            if not skip_cond:
                total += max(_flops(j, trips) for j in _sub_jaxprs(eqn.params["branches"]))
        elif name == "scan":
            body = eqn.params["jaxpr"].jaxpr
            plain = _flops(body, trips, skip_cond=True)
            in_cond = _flops(body, trips) - plain
            chunks = trips.get("cond_in_scan")
            total += eqn.params["length"] * plain
            total += (eqn.params["length"] if chunks is None else chunks) * in_cond
        else:
            total += sum(_flops(j, trips) for v in eqn.params.values() for j in _sub_jaxprs(v))
    return total


def count_flops(fn, *args, trips: dict | None = None) -> int:
    """2 × multiply-adds of every ``dot_general`` that ``fn(*args)`` executes: a ``scan``
    body counts ``length`` times, a ``cond`` its costliest branch. The model's data-dependent
    loops count as ``trips`` says (:func:`executed_trips`): its ``while`` (the chunks of present
    neighbours it diffuses) ``trips["while"]`` times, and a ``cond`` inside a ``scan`` (the
    chunks of present agents the encoder LSTM runs) ``trips["cond_in_scan"]`` times per scan."""
    trips = {"while": 1, **(trips or {})}
    return _flops(jax.make_jaxpr(fn)(*args).jaxpr, trips)


def executed_trips(cfg, batch: dict, num_units: int) -> dict:
    """The chunks ``batch`` makes the model run: of the present neighbours it diffuses
    (``geometry.present_units``: the nearest ``diffusion.max_neighbours`` present ones) and of
    the present agents its encoder LSTM runs (``encoders.present_rows``)."""
    from cdstraj_jax.models import encoders

    nbr_id = np.asarray(batch["nbr_id"])
    b, n_slots = nbr_id.shape
    c = min(cfg.model.max_neighbours, n_slots)
    m_sel = min(cfg.diffusion.max_neighbours, c)
    valid = (nbr_id >= 0) & np.asarray(batch["nbr_hist_mask"]).any(-1)
    count = valid.sum(1)
    present = int(np.minimum(count, m_sel).sum())
    agents = int(np.asarray(batch["hist_mask"]).any(-1).sum() + np.minimum(count, c).sum())
    return {
        "while": -(-present // geometry.diffusion_chunk(b * m_sel, num_units)),
        "cond_in_scan": -(-agents // encoders.present_chunk(b * (1 + c))),
    }


# --------------------------------------------------------------------------------------------
# The JAX side.
# --------------------------------------------------------------------------------------------


class JaxRunner:
    """This project's train step or ``predict`` for one case, compiled and ready to time."""

    def __init__(self, cfg, state, case: str, batch: dict, devices: int = 1):
        self.case = parse_case(case)
        self.key = jax.random.key(0)
        self.calls = 0
        self.devices = devices if self.case["kind"] == "train" else 1
        if self.case["kind"] == "train":
            # On several host devices the step is the data-parallel one `cdstraj train` runs
            # there: the batch split over the mesh, the state replicated.
            _, mesh, steps = loop.compiled_steps(cfg, 1000, tuple(jax.devices()[: self.devices]))
            self.step = steps["nll"]
            self.state = jax.tree.map(lambda x: x.copy(), state)  # donated by every step
            if mesh is not None:
                replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
                self.state = jax.device_put(self.state, replicated)
            self.batch = loop._device_batch(batch, mesh)
            trips = executed_trips(cfg, batch, cfg.diffusion.train_units)
            self.gflop = count_flops(self.step, self.state, self.batch, self.key, trips=trips)
            self.gflop /= 1e9
        else:
            self.params = state.params
            self.batch = model.model_inputs(batch)
            c = self.case
            self.kw = dict(
                schedule=model.default_schedule(cfg),
                sampler=config_sampler(cfg, c["method"], c["steps"]),
                num_units=cfg.diffusion.num_units,
            )
            self.gflop = (
                count_flops(
                    lambda p, b, k: model.apply(p, b, key=k, train=False, **self.kw),
                    self.params,
                    self.batch,
                    self.key,
                    trips=executed_trips(cfg, batch, cfg.diffusion.num_units),
                )
                / 1e9
            )
        t0 = time.perf_counter()
        self.call()
        self.compile_seconds = time.perf_counter() - t0

    def call(self):
        self.calls += 1
        key = jax.random.fold_in(self.key, self.calls)
        if self.case["kind"] == "train":
            self.state, metrics = self.step(self.state, self.batch, key)
            jax.block_until_ready(metrics)
        else:
            out = model.predict(self.params, self.batch, key, **self.kw)
            jax.block_until_ready(out.mu)

    def once(self) -> float:
        t0 = time.perf_counter()
        self.call()
        return time.perf_counter() - t0


# --------------------------------------------------------------------------------------------
# The torch peer (a second process).
# --------------------------------------------------------------------------------------------


class Peer:
    """``torch_cdstraj.py --serve``, one JSON line per request."""

    def __init__(self, args, data_path: str):
        script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "torch_cdstraj.py")
        cmd = [sys.executable, script, "--serve", "--data", data_path]
        if args.config:
            cmd += ["--config", args.config]
        for s in args.set:
            cmd += ["--set", s]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.hello = json.loads(self.proc.stdout.readline())

    @property
    def ok(self) -> bool:
        return bool(self.hello.get("ready"))

    def ask(self, **req) -> dict:
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the torch peer exited (status {self.proc.wait()})")
        return json.loads(line)

    def close(self):
        with contextlib.suppress(OSError):
            self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
            self.proc.stdin.close()
        self.proc.wait()


# --------------------------------------------------------------------------------------------
# The run.
# --------------------------------------------------------------------------------------------


def case_batches(cfg, ds: SampleDataset, cases) -> dict[str, dict]:
    """One batch per case: the first training batch of that size (mirrored as training
    mirrors it) for a train step; the first ``train``-split batch for prediction."""
    keys = model.TRAIN_KEYS + model.LOSS_KEYS
    out = {}
    for case in cases:
        c = parse_case(case)
        if c["kind"] == "train":
            from cdstraj_jax.config import override

            bcfg = override(cfg, {"train.batch_size": str(c["batch"])})
            _, batch = next(loop.train_batch(ds, bcfg, 0))
        else:
            batch = next(ds.batches("train", c["batch"], seed=0))
        if len(batch["hist"]) != c["batch"]:
            raise SystemExit(f"{case}: the data has fewer than {c['batch']} training windows")
        out[case] = {k: np.asarray(batch[k]) for k in keys if k in batch}
    return out


def save_shared(path: str, flat_params: dict, batches: dict) -> None:
    arrays = {f"param/{k}": v for k, v in flat_params.items()}
    for case, batch in batches.items():
        arrays.update({f"batch/{case}/{k}": v for k, v in batch.items()})
    np.savez(path, **arrays)


def record(impl, case, times, compile_s, gflop, peaks, batch, extra=None) -> dict:
    best = min(times)
    peak = max(peaks)
    res = {
        "impl": impl,
        "case": case,
        "seconds": best,
        "median_seconds": float(np.median(times)),
        "samples_per_s": batch / best,
        "compile_seconds": compile_s,
        "gflop": gflop,
        "gflop_per_s": gflop / best,
        "peak_gflop_per_s": peak,
        "fraction_of_peak": gflop / best / peak,
        "repeats": len(times),
    }
    res.update(extra or {})
    return res


def run(args) -> list[dict]:
    cfg = benchmark_config(args.config, args.set, 64)
    cases = args.cases or list(CASES)
    for c in cases:
        if c not in CASES:
            raise SystemExit(f"unknown case {c!r}; known: {list(CASES)}")
    impls = args.impls
    with contextlib.ExitStack() as stack:
        if args.data:
            ds = SampleDataset(args.data)
        else:
            ds = stack.enter_context(bundled_samples(cfg))
        batches = case_batches(cfg, ds, cases)
    optimizer, _, _ = loop.compiled_steps(cfg, 1000, (jax.devices()[0],))
    state = loop.init_state(cfg, optimizer)
    results = []
    peer = stack_tmp = None
    torch_impls = [i for i in impls if i != "jax"]
    if torch_impls:
        stack_tmp = tempfile.TemporaryDirectory()
        tmp = os.path.join(stack_tmp.name, "shared.npz")
        from torch_cdstraj import jax_flat_params

        save_shared(tmp, jax_flat_params(state.params), batches)
        peer = Peer(args, tmp)
        if not peer.ok:
            results.append({"skipped": peer.hello.get("skipped", "torch peer unavailable")})
            peer.close()
            peer, torch_impls = None, []
            impls = [i for i in impls if i == "jax"]
    # One 2-thread matmul, and with several host devices one matmul on each at once: the
    # faster is the peak (as in denoise.py).
    jax_peaks = [make_peak(devices=d) for d in sorted({1, args.devices})]
    meta = {
        "config": cfg.name,
        "params": model.param_count(state.params),
        "jax": jax.__version__,
        "cpu": cpu_name(),
    }
    if peer is not None:
        meta.update(torch=peer.hello.get("torch"), torch_threads=peer.hello.get("threads"))
    try:
        for case in cases:
            c = parse_case(case)
            long = c.get("steps", 0) >= 100 and c["batch"] >= 256  # minutes a call for torch
            prepared = {}
            if "jax" in impls:
                r = JaxRunner(cfg, state, case, batches[case], args.devices)
                prepared["jax"] = (r.once, r.compile_seconds, r.gflop, os.getpid())
                jax_devices = r.devices
            eager_gflop = None
            for impl in torch_impls:
                rep = peer.ask(cmd="prepare", impl=impl, case=case, warmup_calls=1 if long else 2)
                gflop = rep["gflop"] if rep["gflop"] is not None else eager_gflop
                if impl == "torch-eager":
                    eager_gflop = gflop
                prepared[impl] = (
                    lambda impl=impl, case=case: peer.ask(cmd="run", impl=impl, case=case)[
                        "seconds"
                    ],
                    rep["compile_seconds"],
                    gflop,
                    peer.proc.pid,
                )
            if "torch-compile" in prepared and prepared["torch-compile"][2] is None:
                # torch-compile alone: count the same network eagerly
                rep = peer.ask(cmd="prepare", impl="torch-eager", case=case)
                p = prepared["torch-compile"]
                prepared["torch-compile"] = (p[0], p[1], rep["gflop"], p[3])
            times = {i: [] for i in prepared}
            peaks = {"jax": [], "torch": []}
            repeats = args.repeats_long if long else args.repeats
            for _ in range(repeats):
                if "jax" in prepared:
                    peaks["jax"] += [
                        flop / timed(once, os.getpid(), args.max_foreign, args.tries) / 1e9
                        for once, flop in jax_peaks
                    ]
                if peer is not None:
                    peaks["torch"].append(peer.ask(cmd="peak")["gflop_per_s"])
                for impl, (once, _, _, pid) in prepared.items():
                    times[impl].append(timed(once, pid, args.max_foreign, args.tries))
            for impl, (_, compile_s, gflop, _) in prepared.items():
                lib_peaks = peaks["jax" if impl == "jax" else "torch"]
                res = record(impl, case, times[impl], compile_s, gflop, lib_peaks, c["batch"], meta)
                if impl == "jax":
                    res["devices"] = jax_devices
                results.append(res)
                _print(res, args.json)
            if peer is not None:
                peer.ask(cmd="drop", case=case)
    finally:
        if peer is not None:
            peer.close()
        if stack_tmp is not None:
            stack_tmp.cleanup()
    return results


def cpu_name() -> str:
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    return "unknown"


def _print(res: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(res), flush=True)
        return
    print(
        f"{res['case']:>22} {res['impl']:>13} {res['seconds'] * 1e3:10.1f} ms "
        f"{res['samples_per_s']:9.1f} samples/s {res['gflop']:8.2f} GFLOP "
        f"{100 * res['fraction_of_peak']:4.0f}% of {res['peak_gflop_per_s']:.0f} GFLOP/s "
        f"(compile {res['compile_seconds']:.1f} s)",
        flush=True,
    )


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/ngsim.py", help="config (configs/ngsim.py)")
    p.add_argument("--set", action="append", default=[], help="config override KEY=VALUE")
    p.add_argument("--data", help="a sample directory (default: the bundled SUMO scenes)")
    p.add_argument("--cases", nargs="+", help=f"subset of {list(CASES)}")
    p.add_argument("--impls", nargs="+", default=list(IMPLS), choices=IMPLS)
    p.add_argument("--repeats", type=int, default=5, help="timed runs per case (5)")
    p.add_argument(
        "--repeats-long",
        type=int,
        default=1,
        help="timed runs of predict-b256-ddpm100 (1; its torch calls take minutes, and "
        "torch.compile warms up with one call there, not two)",
    )
    p.add_argument(
        "--max-foreign",
        type=float,
        default=0.03,
        help="redo a run (>= 50 ms) while other processes use more than this CPU share (0.03)",
    )
    p.add_argument("--tries", type=int, default=8, help="runs at most, per timed run (8)")
    p.add_argument(
        "--devices",
        type=int,
        default=1,
        help="XLA host devices for the JAX train cases (1): with 2, the data-parallel step "
        "`cdstraj train` runs under XLA_FLAGS=--xla_force_host_platform_device_count=2",
    )
    p.add_argument("--json", action="store_true", help="one JSON line per implementation and case")
    return p.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    configure_host_devices(args.devices)  # before JAX starts its backend
    for res in run(args):
        if "skipped" in res:
            print(json.dumps(res) if args.json else res["skipped"], flush=True)


if __name__ == "__main__":
    main()
