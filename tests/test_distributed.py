"""Training across processes: two processes on one machine (``jax.distributed`` with its
coordinator on 127.0.0.1, CPU collectives over gloo, one CPU device each, one shared workdir),
stopped and resumed, end with the parameters, losses and validation of one uninterrupted
process with two devices and ``train.data_readers=2``: the same global batches, the same
program."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from cdstraj_jax.config import Config, DataConfig, load_config, override
from cdstraj_jax.data.dataset import SampleDataset, write_samples
from cdstraj_jax.errors import InputError
from cdstraj_jax.training import loop
from cdstraj_jax.training.checkpoint import Checkpointer
from tests.conftest import tiny_tracks
from tests.helpers import TINY

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 300  # a hung collective fails the test instead of blocking the suite

# 48 training samples in 5 shards (10 each, the last 8): the two readers are dealt unequal
# shares of them, and the shorter one pads its last batches.
DATA_CFG = DataConfig(t0_stride=16, split_fractions=(0.6, 0.2, 0.2), shard_size=10)
# The tests' tiny model without diffusion and the temporal LSTM: a third of the compile time of
# the train step and of the validation, which dominate this test; tests/test_training.py checks
# the full model's sharded step against one device's.
MODEL = dataclasses.replace(TINY.model, use_diffusion=False, use_temporal_encoder=False)

CONFIG_FILE = f"""
from cdstraj_jax.config import Config, DataConfig, DiffusionConfig, ModelConfig, TrainConfig


def get_config():
    return Config(
        name="tiny-distributed",
        data=DataConfig(**{DATA_CFG.__dict__!r}),
        model=ModelConfig(**{MODEL.__dict__!r}),
        diffusion=DiffusionConfig(**{TINY.diffusion.__dict__!r}),
        train=TrainConfig(
            batch_size=8,
            eval_batch_size=32,
            mse_epochs=0,  # one stage: one train step to compile
            nll_epochs=2,
            warmup_steps=2,
            log_every_steps=1,
            checkpoint_every_steps=4,
            keep_checkpoints=2,
            val_num_units=2,
            val_max_batches=1,
            mirror_prob=0.5,
            tensorboard=False,
        ),
    )
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_env(devices: int) -> dict:
    """The test session's environment (conftest's XLA flags: backend optimisation level 0, the
    shared compilation cache) with ``devices`` forced CPU devices per process."""
    env = dict(os.environ)
    flags = [
        f
        for f in env.get("XLA_FLAGS", "").split()
        if not f.startswith("--xla_force_host_platform_device_count")
    ]
    if devices > 1:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    env["XLA_FLAGS"] = " ".join(flags)
    env["JAX_PLATFORMS"] = "cpu"
    return env


def train_command(cfg_file, workdir, data, *extra) -> list[str]:
    return [
        sys.executable,
        "-m",
        "cdstraj_jax.cli",
        "train",
        "--config",
        str(cfg_file),
        "--workdir",
        str(workdir),
        "--data",
        str(data),
        "--no-progress",
        "--json",
        *extra,
    ]


def run_together(jobs: dict, logs: Path) -> dict:
    """Runs ``{name: (command, env)}`` side by side; ``{name: (returncode, stdout, stderr)}``.
    Output goes to files (a full pipe would stall one process, and the others in the
    collective it is absent from)."""
    procs = {}
    for name, (cmd, env) in jobs.items():
        out, err = open(logs / f"{name}.out", "w"), open(logs / f"{name}.err", "w")  # noqa: SIM115
        procs[name] = (subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=err), out, err)
    deadline = time.monotonic() + TIMEOUT_S
    try:
        for proc, _, _ in procs.values():
            proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        for proc, _, _ in procs.values():
            proc.kill()
            proc.wait()
        pytest.fail(f"training processes still running after {TIMEOUT_S} s (a hang?)")
    finally:
        for _, out, err in procs.values():
            out.close()
            err.close()
    return {
        name: (
            proc.returncode,
            (logs / f"{name}.out").read_text(),
            (logs / f"{name}.err").read_text(),
        )
        for name, (proc, _, _) in procs.items()
    }


def stored_state(workdir, cfg, which="last"):
    """``(state, meta)`` of a run's checkpoint, read back with the project's restore."""
    ck = Checkpointer(workdir)
    try:
        return ck.restore(loop.init_state(cfg, loop.make_optimizer(cfg, 1)), which=which)
    finally:
        ck.close()


def records(workdir, kind):
    lines = (Path(workdir) / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


PROCESS_SCRIPT = """
import json, sys
from cdstraj_jax.training import distributed

# `cdstraj train ... --coordinator 127.0.0.1:PORT --num-processes 2 --process-id I` does this
# and then one train(); here a run is stopped and resumed, both in the same process.
distributed.initialize("127.0.0.1:{port}", num_processes=2, process_id=int(sys.argv[1]))
from cdstraj_jax.config import load_config
from cdstraj_jax.training.loop import train

cfg = load_config({cfg_file!r})
first = train(cfg, {workdir!r}, {data!r}, progress=False, stop_after_steps={stop})
second = train(cfg, {workdir!r}, {data!r}, progress=False, resume=True)
print(json.dumps({{"first": first, "second": second}}))
"""
STOP_AT = 5  # mid-way through the first epoch, after the periodic checkpoint at step 4


@pytest.mark.slow
def test_two_processes_train_as_one_process_with_two_devices(tmp_path):
    data = tmp_path / "samples"
    write_samples(tiny_tracks(), data, DATA_CFG)
    assert len(SampleDataset(data).manifest["splits"]["train"]["shards"]) == 5
    cfg_file = tmp_path / "tiny_distributed.py"
    cfg_file.write_text(CONFIG_FILE)
    cfg = load_config(cfg_file)
    shared = tmp_path / "two-processes"  # one workdir for both: orbax writes one checkpoint
    script = tmp_path / "process.py"
    script.write_text(
        PROCESS_SCRIPT.format(
            port=free_port(),
            cfg_file=str(cfg_file),
            workdir=str(shared),
            data=str(data),
            stop=STOP_AT,
        )
    )
    jobs = {f"process{i}": ([sys.executable, str(script), str(i)], child_env(1)) for i in range(2)}
    jobs["reference"] = (
        train_command(cfg_file, tmp_path / "reference", data, "--set", "train.data_readers=2"),
        child_env(2),
    )
    results = run_together(jobs, tmp_path)
    for name, (rc, _, err) in results.items():
        assert rc == 0, f"{name}:\n{err[-3000:]}"
    # stdout: JSON (after gloo's line about its peers)
    out = {name: json.loads(text[text.index("{") :]) for name, (_, text, _) in results.items()}
    ref = out["reference"]
    assert ref["status"] == "done" and ref["step"] == ref["total_steps"] > 2 * STOP_AT
    for name in ("process0", "process1"):
        first, second = out[name]["first"], out[name]["second"]
        assert (first["status"], first["step"]) == ("interrupted", STOP_AT)
        assert (second["status"], second["step"]) == ("done", ref["step"])
        assert second["total_steps"] == ref["total_steps"]
        assert second["best"] == pytest.approx(ref["best"], rel=1e-5)

    # Every stored leaf (step, parameters, optimizer state) of the last checkpoint.
    two, two_meta = stored_state(shared, cfg)
    one, one_meta = stored_state(tmp_path / "reference", override(cfg, ["train.data_readers=2"]))
    assert two_meta["step"] == one_meta["step"] == ref["step"]
    assert two_meta["readers"] == one_meta["readers"] == 2
    flat_two = jax.tree_util.tree_flatten_with_path(two)[0]
    flat_one = jax.tree.leaves(one)
    assert len(flat_two) == len(flat_one) > 10
    for (path, a), b in zip(flat_two, flat_one, strict=True):
        np.testing.assert_allclose(
            np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6, err_msg=jax.tree_util.keystr(path)
        )
    fresh = loop.init_state(cfg, loop.make_optimizer(cfg, 1))
    moved = [
        float(np.abs(np.asarray(a) - np.asarray(b)).max())
        for a, b in zip(jax.tree.leaves(two.params), jax.tree.leaves(fresh.params), strict=True)
    ]
    assert max(moved) > 1e-3  # training moved the parameters at all

    # Process 0 alone logged: one record per step, the reference's losses, the same validation.
    steps_two, steps_one = records(shared, "step"), records(tmp_path / "reference", "step")
    assert [r["step"] for r in steps_two] == list(range(1, ref["step"] + 1))
    for key in ("loss", "grad_norm", "mse", "nll"):
        np.testing.assert_allclose(
            [r[key] for r in steps_two], [r[key] for r in steps_one], rtol=1e-5, err_msg=key
        )
    epochs_two, epochs_one = records(shared, "epoch"), records(tmp_path / "reference", "epoch")
    assert len(epochs_two) == len(epochs_one) == 2
    for a, b in zip(epochs_two, epochs_one, strict=True):
        assert a["val_rmse_mean_m"] == pytest.approx(b["val_rmse_mean_m"], rel=1e-5)
    assert json.loads((shared / "config.json").read_text())["name"] == "tiny-distributed"
    best_two, _ = stored_state(shared, cfg, which="best")
    assert int(best_two.step) == int(stored_state(tmp_path / "reference", cfg, "best")[0].step)


def test_data_readers_must_divide_the_batch_and_match_the_processes():
    base = override(Config(), ["train.batch_size=8"])
    assert loop.data_readers(base) == jax.process_count() == 1
    assert loop.data_readers(override(base, ["train.data_readers=4"])) == 4
    with pytest.raises(InputError, match="not divisible by 3 data readers"):
        loop.data_readers(override(base, ["train.data_readers=3"]))
    with pytest.raises(InputError, match="'train.data_readers': value 0"):
        override(base, ["train.data_readers=0"])  # refused by its rule (config_rules)
    built = dataclasses.replace(base, train=dataclasses.replace(base.train, data_readers=0))
    with pytest.raises(InputError, match="train.data_readers: value 0"):
        loop.data_readers(built)  # a config built in Python reaches the loop's own check


def test_readers_together_give_the_global_batches_and_their_augmentation(tmp_path):
    data = tmp_path / "samples"
    write_samples(tiny_tracks(), data, DATA_CFG)
    ds = SampleDataset(data)
    cfg = load_config(_write(tmp_path / "cfg.py", CONFIG_FILE))
    assert cfg.train.mirror_prob > 0
    for epoch in (0, 1):
        whole = list(loop.train_batch(ds, cfg, epoch, 2, num_readers=2))
        parts = [
            list(loop.train_batch(ds, cfg, epoch, 2, num_readers=2, reader_index=r))
            for r in range(2)
        ]
        assert len(whole) == len(parts[0]) == len(parts[1]) > 1
        for (b, batch), (b0, p0), (b1, p1) in zip(whole, *parts, strict=True):
            assert b == b0 == b1 and len(p0["agent_id"]) == cfg.train.batch_size // 2
            for k in batch:
                np.testing.assert_array_equal(batch[k], np.concatenate([p0[k], p1[k]]), k)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_train_flags_join_the_distributed_run_before_training(monkeypatch, capsys):
    from cdstraj_jax import cli
    from cdstraj_jax.training import distributed

    calls = []
    monkeypatch.setattr(distributed, "initialize", lambda *a: calls.append(("init", a)))
    monkeypatch.setattr(
        loop, "train", lambda *a, **k: calls.append(("train",)) or {"status": "done"}
    )
    base = ["train", "--config", str(REPO / "configs" / "demo.py"), "--workdir", "w"]
    base += ["--data", "d"]
    flags = ["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "1"]
    assert cli.main(base + flags) == 0
    assert cli.main(base + ["--distributed"]) == 0
    assert cli.main(base) == 0
    assert calls == [
        ("init", ("127.0.0.1:1234", 2, 1)),
        ("train",),
        ("init", (None, None, None)),
        ("train",),
        ("train",),
    ]
    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    text = capsys.readouterr().out
    for flag in ("--distributed", "--coordinator", "--num-processes", "--process-id"):
        assert flag in text
