"""Timing the peer: FLOP counts, the machine's matmul peak, and the ``--serve`` protocol
that ``benchmarks/model_speed.py`` speaks to the peer in a second process."""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from torch_peer._torch import torch
from torch_peer.jax_bridge import load_jax_params
from torch_peer.network import TorchCDSTraj
from torch_peer.training import make_optimizer, to_torch_batch, train_step


def _lstm_flops(*args, out_shape=None, **kw):
    """``aten.mkldnn_rnn_layer``: ``input [T, N, in]``, ``w_ih [4h, in]``, ``w_hh [4h, h]``."""
    inp, w_ih, w_hh = args[0], args[1], args[2]
    t, n = inp[0], inp[1]
    return 2 * t * n * w_ih[0] * (w_ih[1] + w_hh[1])


def _lstm_backward_flops(*args, out_shape=None, **kw):
    """Backward of the LSTM layer: the gradients of the input, the state and both weights,
    twice the forward's matmul work."""
    inp, w_ih, w_hh = args[0], args[1], args[2]
    t, n = inp[0], inp[1]
    return 4 * t * n * w_ih[0] * (w_ih[1] + w_hh[1])


def count_flops(fn) -> int:
    """Matmul FLOPs (2·MACs) of ``fn()`` by ``torch.utils.flop_counter`` (``nn.LSTM``'s
    oneDNN kernel counted by its shapes)."""
    from torch.utils.flop_counter import FlopCounterMode

    aten = torch.ops.aten
    custom = {aten.mkldnn_rnn_layer: _lstm_flops}
    if hasattr(aten, "mkldnn_rnn_layer_backward"):
        custom[aten.mkldnn_rnn_layer_backward] = _lstm_backward_flops
    with FlopCounterMode(display=False, custom_mapping=custom) as fc:
        fn()
    return int(fc.get_total_flops())


def make_peak(n: int = 2048):
    """``once() -> seconds`` of an ``n×n @ n×n`` fp32 matmul, and its FLOPs."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b

    def once() -> float:
        t0 = time.perf_counter()
        a @ b
        return time.perf_counter() - t0

    return once, 2 * n**3


def parse_case(case: str) -> dict:
    """``train-b64`` → ``{"kind": "train", "batch": 64}``; ``predict-b32-ddim10`` → also
    ``method``, ``steps``."""
    parts = case.split("-")
    out = {"kind": parts[0], "batch": int(parts[1][1:])}
    if out["kind"] == "predict":
        spec = parts[2]
        method = spec.rstrip("0123456789")
        out.update(method=method, steps=int(spec[len(method) :]))
    return out


class Runner:
    """One implementation (eager or compiled) of one case, ready to time."""

    def __init__(
        self,
        cfg,
        flat_params,
        impl: str,
        case: str,
        batch_np: dict,
        num_units: int,
        warmup_calls: int = 2,
    ):
        self.cfg, self.impl, self.case = cfg, impl, parse_case(case)
        torch.manual_seed(0)
        self.model = TorchCDSTraj(cfg)
        load_jax_params(self.model, flat_params)
        if impl == "torch-compile":
            self.model.compile_parts()
        self.batch = to_torch_batch(batch_np)
        self.num_units = num_units
        if self.case["kind"] == "train":
            self.model.train()
            self.opt = make_optimizer(cfg, self.model)
        else:
            self.model.eval()
        t0 = time.perf_counter()
        if impl == "torch-eager":  # one warm-up call, its FLOPs counted
            self.gflop = count_flops(self.call) / 1e9
        else:  # the first call compiles, the second warms up; compiled code runs no aten ops
            for _ in range(warmup_calls):  # to count, so the same network's eager count stands
                self.call()
            self.gflop = None
        self.compile_seconds = time.perf_counter() - t0

    def call(self):
        if self.case["kind"] == "train":
            return train_step(self.cfg, self.model, self.opt, self.batch)
        with torch.inference_mode():
            out = self.model(
                self.batch,
                train=False,
                num_units=self.num_units,
                method=self.case["method"],
                steps=self.case["steps"],
            )
        return out["mu"]

    def once(self) -> float:
        t0 = time.perf_counter()
        self.call()
        return time.perf_counter() - t0


def serve(args) -> None:
    """JSON lines on stdin: ``{"cmd": "prepare", "impl", "case"}`` → ``{"compile_seconds",
    "gflop"}``; ``{"cmd": "run", "impl", "case"}`` → ``{"seconds"}``; ``{"cmd": "peak"}`` →
    ``{"gflop_per_s"}``; ``{"cmd": "drop", "case"}`` frees a case's runners."""
    from cdstraj_jax.config import Config, load_config, override

    cfg = load_config(args.config, args.set) if args.config else override(Config(), args.set)
    data = np.load(args.data, allow_pickle=False)
    flat = {k[len("param/") :]: data[k] for k in data.files if k.startswith("param/")}
    runners: dict[tuple[str, str], Runner] = {}
    peak_once, peak_flop = make_peak()
    print(
        json.dumps({"ready": True, "torch": torch.__version__, "threads": torch.get_num_threads()}),
        flush=True,
    )
    for line in sys.stdin:
        req = json.loads(line)
        cmd = req["cmd"]
        if cmd == "prepare":
            case = req["case"]
            prefix = f"batch/{case}/"
            batch = {k[len(prefix) :]: data[k] for k in data.files if k.startswith(prefix)}
            r = Runner(
                cfg,
                flat,
                req["impl"],
                case,
                batch,
                req.get("num_units") or cfg.diffusion.num_units,
                req.get("warmup_calls", 2),
            )
            runners[(req["impl"], case)] = r
            reply = {"compile_seconds": r.compile_seconds, "gflop": r.gflop}
        elif cmd == "run":
            reply = {"seconds": runners[(req["impl"], req["case"])].once()}
        elif cmd == "peak":
            reply = {"gflop_per_s": peak_flop / peak_once() / 1e9}
        elif cmd == "drop":
            for key in [k for k in runners if k[1] == req["case"]]:
                del runners[key]
            reply = {}
        else:
            break
        print(json.dumps(reply), flush=True)
