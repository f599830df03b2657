"""The training loop end to end on tiny data: logs, checkpoints, exact resume, NaN stop,
workdir safety, and the data-parallel step on two host devices."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
import time

import chex
import jax
import numpy as np
import pytest

from cdstraj_jax.cli import main
from cdstraj_jax.config import override, refit
from cdstraj_jax.data.dataset import SampleDataset, write_samples
from cdstraj_jax.errors import InputError, TrainingDiverged
from cdstraj_jax.training import loop
from cdstraj_jax.training.checkpoint import Checkpointer
from cdstraj_jax.training.summary import summarize_run
from tests.conftest import tiny_tracks
from tests.helpers import CFG, DATA_CFG

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    d = tmp_path_factory.mktemp("data") / "samples"
    write_samples(tiny_tracks(), d, DATA_CFG)
    return str(d)


def leaves(state):
    return jax.tree.map(np.asarray, state.params.state)


def restore_last(workdir, cfg):
    ck = Checkpointer(workdir)
    optimizer, _, _ = loop.compiled_steps(cfg, 1, tuple(jax.devices()))
    state, meta = ck.restore(loop.init_state(cfg, optimizer))
    ck.close()
    return state, meta


def test_train_writes_logs_checkpoints_and_config(tmp_path, samples):
    out = loop.train(CFG, tmp_path / "run", samples, progress=False)
    assert out["status"] == "done" and out["step"] == out["total_steps"]
    run = tmp_path / "run"
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in records if r["kind"] == "step"]
    epochs = [r for r in records if r["kind"] == "epoch"]
    assert [r["stage"] for r in steps][0] == "mse" and steps[-1]["stage"] == "nll"
    assert len(epochs) == 2 and all("val_rmse_5s_m" in r for r in epochs)
    assert all(np.isfinite(r["loss"]) for r in steps)
    assert json.loads((run / "config.json").read_text())["train"]["batch_size"] == 16
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
    ck = Checkpointer(run)
    assert ck.latest_step() == out["step"]
    assert ck.best_value() == out["best"]["val_rmse_mean_m"]
    ck.close()


def test_resume_ends_with_the_same_parameters(tmp_path, samples):
    full = loop.train(CFG, tmp_path / "a", samples, progress=False)
    part = loop.train(CFG, tmp_path / "b", samples, progress=False, stop_after_steps=5)
    assert part["status"] == "interrupted" and part["step"] == 5
    _, at5 = restore_last(tmp_path / "b", CFG)
    assert at5["step"] == 5 and 0 < at5["train_s"] <= part["train_s"]
    traces = loop.TRACE_COUNTS["train_step"]
    t0 = time.perf_counter()
    again = loop.train(CFG, tmp_path / "b", samples, progress=False, resume=True)
    resumed_s = time.perf_counter() - t0
    assert again["step"] == full["step"]
    # The restored state reaches the step placed as a fresh one: nothing is traced again.
    assert loop.TRACE_COUNTS["train_step"] == traces
    # The wall time counts both sessions: the first up to the checkpoint resumed from.
    assert resumed_s < again["train_s"] <= at5["train_s"] + resumed_s
    a, _ = restore_last(tmp_path / "a", CFG)
    b, b_meta = restore_last(tmp_path / "b", CFG)
    assert at5["train_s"] < b_meta["train_s"] <= again["train_s"]
    chex.assert_trees_all_close(leaves(a), leaves(b), atol=1e-6, rtol=1e-6)
    # and training moved the parameters at all
    fresh = loop.init_state(CFG, loop.compiled_steps(CFG, 1, tuple(jax.devices()))[0])
    diff = jax.tree.map(lambda x, y: float(np.abs(x - y).max()), leaves(a), leaves(fresh))
    assert max(jax.tree.leaves(diff)) > 1e-3


def test_workdir_safety(tmp_path, samples):
    loop.train(CFG, tmp_path / "r", samples, progress=False, stop_after_steps=2)
    with pytest.raises(InputError, match="holds checkpoints; pass --resume"):
        loop.train(CFG, tmp_path / "r", samples, progress=False)
    other = dataclasses.replace(CFG, train=dataclasses.replace(CFG.train, learning_rate=0.5))
    with pytest.raises(InputError, match=r"another config \('train.learning_rate': 0.001 there"):
        loop.train(other, tmp_path / "r", samples, progress=False, resume=True)
    with pytest.raises(InputError, match="no checkpoint to resume"):
        loop.train(CFG, tmp_path / "new", samples, progress=False, resume=True)
    longer = dataclasses.replace(CFG, data=dataclasses.replace(DATA_CFG, fut_len=30))
    with pytest.raises(InputError, match="fut_len"):
        loop.train(longer, tmp_path / "x", samples, progress=False)
    assert not (tmp_path / "x").exists()


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, samples, monkeypatch):
    real = loop.train_batch

    def poisoned(ds, cfg, epoch, start_batch=0):
        for b, batch in real(ds, cfg, epoch, start_batch):
            if epoch == 1 and b == 2:  # the third batch of the NLL stage
                batch = {**batch, "hist": np.full_like(batch["hist"], np.nan)}
            yield b, batch

    monkeypatch.setattr(loop, "train_batch", poisoned)
    with pytest.raises(TrainingDiverged, match=r"step (\d+): loss nan") as e:
        loop.train(CFG, tmp_path / "n", samples, progress=False)
    ck = Checkpointer(tmp_path / "n")
    last = ck.latest_step()
    ck.close()
    steps_per_epoch = steps_per_epoch_of(samples)
    assert f"step {steps_per_epoch + 3}: loss nan" in str(e.value)
    assert f"last good checkpoint is step {last}" in str(e.value)
    state, meta = restore_last(tmp_path / "n", CFG)
    assert meta["step"] == last <= steps_per_epoch + 2
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(leaves(state)))


def test_a_huge_step_never_leaves_its_parameters_as_the_last_good_checkpoint(tmp_path, samples):
    """lr 1e30: the first update makes finite parameters of ~1e30 whose loss is not finite.
    That state must not be saved as good (it was, when the loss checked was the one computed
    before the update)."""
    from cdstraj_jax.config import override

    cfg = override(CFG, ["train.learning_rate=1e30", "train.checkpoint_every_steps=1"])
    with pytest.raises(TrainingDiverged, match=r"step (\d+): loss (nan|inf)") as e:
        loop.train(cfg, tmp_path / "h", samples, progress=False)
    diverged = int(e.value.args[0].split()[1].rstrip(":"))
    ck = Checkpointer(tmp_path / "h")
    last = ck.latest_step()
    ck.close()
    # The state of step `diverged - 1` gave the non-finite loss: it, and nothing after, is kept.
    assert last is not None and last <= diverged - 2
    assert f"last good checkpoint is step {last}" in str(e.value)
    state, _ = restore_last(tmp_path / "h", cfg)
    values = jax.tree.leaves(leaves(state))
    assert all(np.isfinite(x).all() and np.abs(x).max() < 1e6 for x in values)


def test_a_rejected_update_keeps_the_state(samples):
    """The step applies an update only when the loss, gradient and new parameters are finite."""
    from cdstraj_jax.data.dataset import SampleDataset

    devices = tuple(jax.devices()[:1])
    opt, mesh, fns = loop.compiled_steps(CFG, 10, devices)
    state = loop.place(loop.init_state(CFG, opt), devices)  # as the loop holds it: one compile
    before = jax.tree.map(np.asarray, state)
    _, batch = next(iter(loop.train_batch(SampleDataset(samples), CFG, 0)))
    batch = {**batch, "fut": np.full_like(batch["fut"], np.nan)}
    new, metrics = fns["mse"](state, loop._device_batch(batch, mesh), jax.random.key(0))
    assert not bool(metrics["finite"])
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(new), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))


def steps_per_epoch_of(samples):
    from cdstraj_jax.data.dataset import SampleDataset

    return SampleDataset(samples).num_batches("train", CFG.train.batch_size)


SHARDED = textwrap.dedent(
    """
    import os, sys
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = flags + " --xla_force_host_platform_device_count=2"
    import jax, numpy as np
    sys.path.insert(0, {repo!r})
    from cdstraj_jax.data.dataset import SampleDataset
    from cdstraj_jax.training import loop
    from tests.helpers import CFG
    assert len(jax.devices()) == 2
    _, batch = next(loop.train_batch(SampleDataset({samples!r}), CFG, 0))
    opt, mesh, steps = loop.compiled_steps(CFG, 10, tuple(jax.devices()))
    new, metrics = steps["nll"](loop.init_state(CFG, opt), loop._device_batch(batch, mesh),
                                jax.random.key(3))
    assert len(metrics["loss"].sharding.device_set) == 2
    leaves = jax.tree.leaves(jax.tree.map(np.asarray, new.params.state))
    np.savez({out!r}, loss=np.asarray(metrics["loss"]), *leaves)
    """
)


def test_sharded_step_matches_single_device(tmp_path, samples):
    """The step on two host devices (a subprocess, since the device count is fixed when JAX
    starts) against the same step on this process's one device: the same loss and update."""
    out = tmp_path / "two.npz"
    code = SHARDED.format(repo=REPO, samples=samples, out=str(out))
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=600
    )
    assert res.returncode == 0, res.stderr[-3000:]
    _, batch = next(loop.train_batch(SampleDataset(samples), CFG, 0))
    devices = tuple(jax.devices()[:1])
    opt, mesh, steps = loop.compiled_steps(CFG, 10, devices)
    new, metrics = steps["nll"](
        loop.place(loop.init_state(CFG, opt), devices),
        loop._device_batch(batch, mesh),
        jax.random.key(3),
    )
    two = np.load(out)
    one = jax.tree.leaves(jax.tree.map(np.asarray, new.params.state))
    assert np.isfinite(float(metrics["loss"]))
    np.testing.assert_allclose(two["loss"], metrics["loss"], rtol=1e-5, atol=1e-5)
    assert len(two.files) == len(one) + 1
    for i, leaf in enumerate(one):
        np.testing.assert_allclose(two[f"arr_{i}"], leaf, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_sigterm_saves_and_exits_cleanly(tmp_path, samples):
    cfg_file = tmp_path / "cfg.py"
    cfg_file.write_text(
        "import dataclasses, sys\n"
        f"sys.path.insert(0, {REPO!r})\n"
        "from tests.helpers import CFG\n"
        "def get_config():\n"
        "    return dataclasses.replace(CFG, train=dataclasses.replace(CFG.train, nll_epochs=50))\n"
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cdstraj_jax.cli",
            "train",
            "--config",
            str(cfg_file),
            "--workdir",
            str(tmp_path / "w"),
            "--data",
            samples,
            "--no-progress",
            "--json",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    metrics = tmp_path / "w" / "metrics.jsonl"
    import time

    deadline = time.time() + 300
    while time.time() < deadline and not (metrics.exists() and metrics.read_text().count("\n") > 3):
        time.sleep(0.5)
    proc.send_signal(15)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 143, stderr[-2000:]  # 128 + SIGTERM, so scripts can tell
    summary = json.loads(stdout)
    assert summary["status"] == "interrupted" and summary["signal"] == "SIGTERM"
    assert "continue with --resume" in stderr
    ck = Checkpointer(tmp_path / "w")
    assert ck.latest_step() == summary["step"]
    ck.close()


def test_init_from_starts_from_another_runs_parameters(tmp_path, samples):
    pre = tmp_path / "pre"
    loop.train(CFG, pre, samples, progress=False, stop_after_steps=3)
    pre_state, _ = restore_last(pre, CFG)
    cfg = dataclasses.replace(CFG, train=dataclasses.replace(CFG.train, seed=1, init_from=str(pre)))
    optimizer = loop.compiled_steps(cfg, 1, tuple(jax.devices()))[0]
    fresh = loop.init_state(cfg, optimizer)
    started = loop.init_from_run(fresh, optimizer, str(pre))
    chex.assert_trees_all_close(leaves(started), leaves(pre_state), atol=0, rtol=0)
    assert int(started.step) == 0
    diff = jax.tree.map(lambda x, y: float(np.abs(x - y).max()), leaves(started), leaves(fresh))
    assert max(jax.tree.leaves(diff)) > 1e-3
    # Another model shape: a one-line error naming the run, and no workdir is created.
    other = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, encoder_dim=24))
    with pytest.raises(InputError, match="init_from.*encoder_dim"):
        loop.train(other, tmp_path / "new", samples, progress=False)
    assert not (tmp_path / "new").exists()


def scripted_validation(
    monkeypatch, *, per_stage: bool, values=(1.0, 2.0, 3.0, 4.0), against="best"
):
    """2 MSE + ``len(values) − 2`` NLL epochs, patience 2, and a scripted validation (by
    default one that only gets worse after the first epoch: 1, 2, 3, 4 m); each call to the
    returned ``restart`` replays it from the start."""
    state = {}

    def restart():
        state["values"] = iter(values)

    restart()
    monkeypatch.setattr(
        loop, "evaluate_params", lambda *a, **k: {"rmse_mean_m": next(state["values"])}
    )
    tc = dataclasses.replace(
        CFG.train,
        mse_epochs=2,
        nll_epochs=len(values) - 2,
        early_stopping_patience=2,
        early_stopping_per_stage=per_stage,
        early_stopping_against=against,
        tensorboard=False,
        # Only the epoch-end (and interrupt) checkpoints, which hold the patience count; the
        # periodic ones cost an orbax save each and test nothing here.
        checkpoint_every_steps=10_000,
    )
    return dataclasses.replace(CFG, train=tc), restart


@pytest.mark.parametrize(("per_stage", "epochs_run"), [(True, 4), (False, 3)])
def test_early_stopping_patience_counts_within_a_stage(
    tmp_path, samples, monkeypatch, capsys, per_stage, epochs_run
):
    # Counted across stages, patience 2 stops after the first NLL epoch; counted per stage,
    # the NLL stage trains to its end.
    cfg, _ = scripted_validation(monkeypatch, per_stage=per_stage)
    out = loop.train(cfg, tmp_path / "r", samples, progress=False)
    records = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    epochs = [r for r in records if r["kind"] == "epoch"]
    assert [r["epoch"] for r in epochs] == list(range(1, epochs_run + 1))
    assert out["status"] == ("done" if per_stage else "early_stopped")
    assert out["best"]["val_rmse_mean_m"] == 1.0  # the MSE-stage checkpoint stays the best
    # `cdstraj inspect WORKDIR` reads the same history back.
    assert main(["inspect", str(tmp_path / "r"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["epochs_run"] == epochs_run and summary["planned_epochs"] == 4
    assert summary["stopped_early"] is (not per_stage)
    assert (summary["best"]["epoch"], summary["best"]["stage"]) == (1, "mse")
    assert [e["stage"] for e in summary["epochs"]] == ["mse", "mse", "nll", "nll"][:epochs_run]


# The NLL stage improves on itself (3.0 → 2.5) but never on the MSE stage's 1.0 m, then stalls.
STAGE_VALUES = (1.0, 2.0, 3.0, 2.5, 2.6, 2.7, 2.0)


def test_early_stopping_against_the_stage_best(tmp_path, samples, monkeypatch):
    # Against the best over all stages (the default), the NLL stage's 3.0 and 2.5 would be two
    # stale validations and stop the run after epoch 4; against its own best they are two new
    # ones, and only 2.6 and 2.7 count, so it stops after epoch 6.
    cfg, restart = scripted_validation(
        monkeypatch, per_stage=True, values=STAGE_VALUES, against="stage_best"
    )
    # Every checkpoint kept, so the one at the end of epoch 5 can be read after the resume.
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, keep_checkpoints=20))
    out = loop.train(cfg, tmp_path / "r", samples, progress=False)
    records = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records if r["kind"] == "epoch"] == list(range(1, 7))
    assert out["status"] == "early_stopped"
    assert out["best"]["val_rmse_mean_m"] == 1.0  # the best checkpoint is still the global one
    # Interrupted on the last step of epoch 5, before its validation, with the stage's best
    # (2.5) from epoch 4 and no stale validation yet. The resume must validate epoch 5 (it
    # used to start at epoch 6 and skip it) and remember the stage's best (from infinity,
    # 2.6 would be a new best), or it stops at another step; the epoch-end checkpoint of the
    # same step replaces the interrupt's metadata with the counts after that validation.
    from cdstraj_jax.data.dataset import SampleDataset

    per_epoch = SampleDataset(samples).num_batches("train", cfg.train.batch_size)
    restart()
    part = loop.train(cfg, tmp_path / "b", samples, progress=False, stop_after_steps=5 * per_epoch)
    assert part["status"] == "interrupted"
    ck = Checkpointer(tmp_path / "b")
    meta = ck.read_meta()
    ck.close()
    assert (meta["epoch"], meta["batch"], meta["stale"], meta["stage_best"]) == (
        4,
        per_epoch,
        0,
        2.5,
    )
    again = loop.train(cfg, tmp_path / "b", samples, progress=False, resume=True)
    assert (again["status"], again["step"]) == (out["status"], out["step"])
    lines = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    validated = [json.loads(x)["epoch"] for x in lines if json.loads(x)["kind"] == "epoch"]
    assert validated == list(range(1, 7))
    ck = Checkpointer(tmp_path / "b")
    meta = ck.read_meta(5 * per_epoch)
    ck.close()
    assert (meta["epoch"], meta["batch"], meta["stale"], meta["stage_best"]) == (5, 0, 1, 2.5)
    # A config built in Python is checked by train(), before any workdir is made.
    bad = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, early_stopping_against="s"))
    with pytest.raises(InputError, match="train.early_stopping_against.*'s'"):
        loop.train(bad, tmp_path / "bad", samples, progress=False)
    assert not (tmp_path / "bad").exists()


def test_init_from_checkpoint_picks_the_best_or_the_last(tmp_path, samples, monkeypatch):
    # Validation picks the MSE-stage checkpoint of epoch 1, so best and last differ, as in a
    # pre-training whose NLL epochs never beat its MSE ones.
    cfg, _ = scripted_validation(monkeypatch, per_stage=True)
    pre = tmp_path / "pre"
    out = loop.train(cfg, pre, samples, progress=False)
    assert out["best"]["val_rmse_mean_m"] == 1.0 and out["status"] == "done"
    opt = loop.compiled_steps(cfg, 1, tuple(jax.devices()))[0]
    ck = Checkpointer(pre)
    best, best_meta = ck.restore(loop.init_state(cfg, opt), which="best")
    last, last_meta = ck.restore(loop.init_state(cfg, opt), which="last")
    ck.close()
    assert best_meta["step"] < last_meta["step"] == out["step"]
    fresh = loop.init_state(cfg, opt)
    for which, want in [(None, best), ("best", best), ("last", last)]:
        got = loop.init_from_run(fresh, opt, str(pre), which)
        chex.assert_trees_all_close(leaves(got), leaves(want), atol=0, rtol=0)
    gap = jax.tree.map(lambda x, y: float(np.abs(x - y).max()), leaves(best), leaves(last))
    assert max(jax.tree.leaves(gap)) > 1e-4  # so the two cases above test different things
    # A misspelt value is refused before any workdir is made, init_from or not.
    for init_from in (str(pre), None):
        tc = dataclasses.replace(cfg.train, init_from_checkpoint="latest", init_from=init_from)
        bad = dataclasses.replace(cfg, train=tc)
        with pytest.raises(InputError, match="train.init_from_checkpoint.*'latest'"):
            loop.train(bad, tmp_path / "bad", samples, progress=False)
        assert not (tmp_path / "bad").exists()


SCENE_SPLIT = (("train", ("sc0", "sc1", "sc2")), ("val", ("sc3",)), ("test", ("sc4",)))


def test_refit_trains_without_validation_and_keeps_the_last_checkpoint(tmp_path):
    ordinary = dataclasses.replace(DATA_CFG, split_scenes=SCENE_SPLIT)
    cfg = refit(dataclasses.replace(CFG, data=ordinary))
    data = tmp_path / "refit-samples"
    write_samples(tiny_tracks(), data, cfg.data)
    ds = SampleDataset(data)
    assert ds.num_samples("val") == 0 and ds.num_samples("train") > 0
    out = loop.train(cfg, tmp_path / "run", str(data), progress=False)
    assert out["status"] == "done" and out["step"] == out["total_steps"]
    assert out["best"] == {} and out["checkpoint_selection"] == "last"
    records = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    epochs = [r for r in map(json.loads, records) if r["kind"] == "epoch"]
    # one bare record per epoch's end, no validation
    assert [r["epoch"] for r in epochs] == [1, 2] and not any("val_" in k for k in epochs[0])
    ck = Checkpointer(tmp_path / "run")
    assert ck.best.best_step() == ck.latest_step() == out["step"] == epochs[-1]["step"]
    ck.close()
    summary = summarize_run(tmp_path / "run")
    assert summary["checkpoint_selection"] == "last" and summary["epochs_run"] == 2
    assert summary["best"]["step"] == out["step"] and not summary["stopped_early"]
    # The ordinary selection needs a validation split, and "last" refuses early stopping;
    # both before any workdir is made.
    for bad, match in [
        (override(cfg, ["train.checkpoint_selection=val"]), "split 'val' has no samples"),
        (override(cfg, ["train.early_stopping_patience=2"]), "early_stopping_patience: value 2"),
        (
            dataclasses.replace(
                cfg, train=dataclasses.replace(cfg.train, checkpoint_selection="newest")
            ),
            "'newest'",
        ),
        # a config of another explicit split than the windows' (here: the ordinary split)
        (dataclasses.replace(CFG, data=ordinary), "data_config.split_scenes"),
    ]:
        with pytest.raises(InputError, match=match):
            loop.train(bad, tmp_path / "bad", str(data), progress=False)
        assert not (tmp_path / "bad").exists()


def test_last_selection_keeps_the_newest_epoch_over_a_better_validation(
    tmp_path, samples, monkeypatch
):
    # Validation only gets worse (1, 2, 3, 4 m): "val" would keep epoch 1, "last" keeps 4 and
    # still logs every validation.
    cfg, _ = scripted_validation(monkeypatch, per_stage=True)
    cfg = override(cfg, ["train.checkpoint_selection=last", "train.early_stopping_patience=null"])
    out = loop.train(cfg, tmp_path / "run", samples, progress=False)
    assert out["status"] == "done" and out["best"] == {}
    ck = Checkpointer(tmp_path / "run")
    assert ck.best.best_step() == ck.latest_step() == out["step"]
    ck.close()
    summary = summarize_run(tmp_path / "run")
    assert [e["val_rmse_mean_m"] for e in summary["epochs"]] == [1.0, 2.0, 3.0, 4.0]
    assert summary["best"]["epoch"] == 4


def test_a_resumed_run_stops_early_where_an_uninterrupted_one_does(tmp_path, samples, monkeypatch):
    from cdstraj_jax.data.dataset import SampleDataset

    cfg, restart = scripted_validation(monkeypatch, per_stage=False)
    full = loop.train(cfg, tmp_path / "a", samples, progress=False)
    assert full["status"] == "early_stopped"
    # Interrupted one step into epoch 3, after a new best and one stale validation: the
    # resume must remember the stale one, or it trains an epoch more.
    per_epoch = SampleDataset(samples).num_batches("train", cfg.train.batch_size)
    restart()
    part = loop.train(
        cfg, tmp_path / "b", samples, progress=False, stop_after_steps=2 * per_epoch + 1
    )
    assert part["status"] == "interrupted"
    again = loop.train(cfg, tmp_path / "b", samples, progress=False, resume=True)
    assert (again["status"], again["step"]) == (full["status"], full["step"])


# One MSE epoch: one train step to compile; periodic checkpoints off (the test stops and
# resumes to get one after each step it checks).
EMA_CFG = dataclasses.replace(
    CFG,
    train=dataclasses.replace(
        CFG.train, ema_decay=0.9, nll_epochs=0, checkpoint_every_steps=10_000
    ),
)


def test_ema_decay_warms_up_to_its_cap():
    got = loop.ema_decay_at(0.99, np.array([0, 8, 90, 10_000]))
    chex.assert_trees_all_close(got, np.array([0.1, 0.5, 0.91, 0.99]), atol=1e-6, rtol=0)


def test_ema_update_is_the_polyak_average():
    from cdstraj_jax.models.cdstraj import Architecture, Params

    arch = Architecture.of(CFG)
    ema = Params(state={"w": np.array([1.0, 2.0]), "b": np.array(4.0)}, arch=arch)
    new = Params(state={"w": np.array([3.0, -2.0]), "b": np.array(0.0)}, arch=arch)
    out = loop.ema_update(ema, new, np.float32(0.75))
    chex.assert_trees_all_close(
        out.state, {"w": np.array([1.5, 1.0]), "b": np.array(3.0)}, atol=1e-6, rtol=0
    )
    assert out.arch is arch
    with pytest.raises(InputError, match=r"train.ema_decay: 1.5 is not in \(0, 1\)"):
        bad = dataclasses.replace(CFG, train=dataclasses.replace(CFG.train, ema_decay=1.5))
        loop.init_state(bad, loop.make_optimizer(bad, 1))


def test_a_run_keeps_the_moving_average_and_evaluates_it(tmp_path, samples):
    """A one-epoch run, stopped after steps 1, 2 and 3 and resumed: each checkpoint's average
    is the recursion over the parameters each step made, with the warmed-up decay; the best
    checkpoint keeps the average, and ``load_run`` (evaluation) reads it."""
    from cdstraj_jax.evaluation.evaluate import load_run

    run = tmp_path / "ema"
    opt = loop.make_optimizer(EMA_CFG, 1)
    fresh = loop.init_state(EMA_CFG, opt)
    chex.assert_trees_all_close(leaves(fresh), jax.tree.map(np.asarray, fresh.ema.state))
    expect = jax.tree.map(np.asarray, fresh.ema.state)
    for k in (1, 2, 3):
        loop.train(EMA_CFG, run, samples, progress=False, stop_after_steps=k, resume=k > 1)
        state, _ = restore_last(run, EMA_CFG)
        assert int(state.step) == k
        d = float(loop.ema_decay_at(0.9, k - 1))
        expect = jax.tree.map(lambda e, p, d=d: d * e + (1 - d) * p, expect, leaves(state))
        ema = jax.tree.map(np.asarray, state.ema.state)
        chex.assert_trees_all_close(ema, expect, atol=1e-6, rtol=1e-5)
    gap = jax.tree.map(lambda a, b: float(np.abs(a - b).max()), ema, leaves(state))
    assert max(jax.tree.leaves(gap)) > 1e-4  # the average lags the parameters
    assert state.eval_params is state.ema
    out = loop.train(EMA_CFG, run, samples, progress=False, resume=True)
    assert out["status"] == "done" and out["step"] == steps_per_epoch_of(samples)
    ck = Checkpointer(run)
    best, _ = ck.restore(loop.init_state(EMA_CFG, opt), which="best")
    # A target without the average cannot take this checkpoint: a one-line error.
    with pytest.raises(InputError, match="parameters the model lacks, e.g. '.ema"):
        ck.restore(loop.init_state(CFG, opt), which="best")
    ck.close()
    _, params, _ = load_run(run)
    chex.assert_trees_all_close(
        jax.tree.map(np.asarray, params.state), jax.tree.map(np.asarray, best.ema.state)
    )
    gap = jax.tree.map(lambda a, b: float(np.abs(a - b).max()), params.state, best.params.state)
    assert max(jax.tree.leaves(gap)) > 1e-4


def test_checkpoints_are_packed_and_the_leaf_by_leaf_layout_still_restores(tmp_path):
    """A checkpoint stores one array per dtype; a state without ``ema`` packs no average and
    restores as ``ema=None``; a checkpoint written leaf by leaf (no ``layout`` in its meta,
    the layout before packing) restores to the same state."""
    import orbax.checkpoint as ocp

    from cdstraj_jax.training.checkpoint import _stored, tree_shapes

    def values(s):
        return [np.asarray(x) for x in jax.tree.leaves(s)]

    opt = loop.make_optimizer(CFG, 1)
    state = loop.init_state(CFG, opt)
    state = dataclasses.replace(state, step=state.step + 7)
    ck = Checkpointer(tmp_path / "r")
    ck.save(1, state, {"epoch": 0})
    ck.close()
    meta = ocp.StandardCheckpointer().metadata(
        tmp_path / "r" / "checkpoints" / "last" / "1" / "state"
    )
    sizes = {k: v.shape for k, v in meta.item_metadata.items()}
    n_float = sum(x.size for x in jax.tree.leaves(state) if x.dtype == np.float32)
    assert sizes["float32"] == (n_float,) and set(sizes) <= {"float32", "int32", "uint32"}
    ck = Checkpointer(tmp_path / "r")
    back, back_meta = ck.restore(jax.eval_shape(lambda: state))
    ck.close()
    assert back.ema is None and back_meta["layout"] == "packed" and int(back.step) == 7
    chex.assert_trees_all_equal(values(back), values(state))

    legacy = ocp.CheckpointManager(
        tmp_path / "old" / "checkpoints" / "last",
        options=ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False),
    )
    old_meta = {"epoch": 0, "step": 7, "shapes": tree_shapes(state)}
    legacy.save(
        7,
        args=ocp.args.Composite(
            state=ocp.args.StandardSave(_stored(state)), meta=ocp.args.JsonSave(old_meta)
        ),
    )
    legacy.wait_until_finished()
    legacy.close()
    ck = Checkpointer(tmp_path / "old")
    old, _ = ck.restore(state)
    ck.close()
    chex.assert_trees_all_equal(values(old), values(state))
