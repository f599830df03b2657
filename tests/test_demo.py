"""``cdstraj demo --overwrite`` removes an earlier demo's outputs and nothing else."""

from __future__ import annotations

import pytest

from cdstraj_jax import demo
from cdstraj_jax.errors import InputError, Terminated


def an_earlier_demo(work):
    (work / "samples").mkdir(parents=True)
    (work / "samples" / "manifest.json").write_text("{}")
    (work / "train").mkdir()
    (work / "train" / "config.json").write_text("{}")
    (work / "figures").mkdir()
    (work / "results.json").write_text("{}")
    (work / ".samples.x1y2.tmp").mkdir()  # left by a killed windowing
    return work


def test_overwrite_removes_the_demo_outputs_only(tmp_path):
    work = an_earlier_demo(tmp_path / "demo")
    demo._remove_demo_outputs(work)
    assert work.is_dir() and not list(work.iterdir())


@pytest.mark.parametrize(
    ("foreign", "named"),
    [
        (lambda w: (w / "notes.txt").write_text("mine"), "'notes.txt'"),
        (lambda w: (w / ".git").mkdir(), "'.git'"),
        (lambda w: (w / "train" / "config.json").unlink(), "'train'"),  # not a run
    ],
)
def test_overwrite_refuses_what_the_demo_did_not_make(tmp_path, foreign, named):
    work = an_earlier_demo(tmp_path / "demo")
    foreign(work)
    before = sorted(p.relative_to(work) for p in work.rglob("*"))
    with pytest.raises(InputError, match=named):
        demo._remove_demo_outputs(work)
    assert sorted(p.relative_to(work) for p in work.rglob("*")) == before


def test_without_overwrite_an_existing_workdir_is_refused(tmp_path):
    work = an_earlier_demo(tmp_path / "demo")
    with pytest.raises(InputError, match="exists; pass --overwrite"):
        demo.run_demo(work)
    assert (work / "results.json").exists()


def test_sigterm_while_windowing_leaves_no_temporary_output(tmp_path):
    """SIGTERM while the demo windows: exit 143, no hidden temporary left, no results."""
    import os
    import signal
    import subprocess
    import sys
    import time

    work = tmp_path / "demo"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cdstraj_jax.cli", "demo", "--workdir", str(work), "--no-progress"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )

    def windowing():
        return work.is_dir() and any(p.name.startswith(".samples.") for p in work.iterdir())

    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not windowing():
        time.sleep(0.02)
    assert windowing(), "the demo did not start windowing"
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1] == "cdstraj demo: terminated"
    assert not [p for p in work.rglob(".*") if p.name.endswith(".tmp")]
    assert not (work / "results.json").exists()


@pytest.mark.parametrize(
    ("signal_name", "raised"), [("SIGTERM", Terminated), ("SIGINT", KeyboardInterrupt)]
)
def test_an_interrupted_training_stops_the_demo(tmp_path, monkeypatch, signal_name, raised):
    """train checkpoints and returns on a signal; the demo must not go on to evaluate."""
    from cdstraj_jax.data import pipeline
    from cdstraj_jax.training import loop

    monkeypatch.setattr(pipeline, "make_windows", lambda tracks, out, cfg: {"splits": {}})
    monkeypatch.setattr(
        loop, "train", lambda *a, **k: {"status": "interrupted", "signal": signal_name, "step": 3}
    )
    with pytest.raises(raised):
        demo.run_demo(tmp_path / "demo", progress=False)
    assert not (tmp_path / "demo" / "results.json").exists()


def test_the_report_gives_the_gain_and_the_majority_share(tmp_path):
    rmse = lambda *v: dict(zip(("1s", "2s", "3s", "4s", "5s"), v, strict=True))  # noqa: E731
    results = {
        "model": {"rmse_m": rmse(0.2, 0.5, 1.0, 1.6, 2.0), "samples": 800},
        "cv": {"rmse_m": rmse(0.25, 0.5, 1.25, 2.0, 4.0)},
        "val": {"lat_accuracy": 0.85, "lon_accuracy": 0.999},
    }
    splits = {
        "val": {
            "lat_maneuver": {"keep": 85, "left": 10, "right": 5},
            "lon_maneuver": {"normal": 99, "braking": 1},
        }
    }
    text = demo.report(results, splits, tmp_path, [str(tmp_path / "figures" / "a.png")])
    lines = text.splitlines()
    assert lines[0] == "[demo] RMSE on the test split (m), 800 windows:"
    assert lines[4].split() == ["gain", "20.0%", "0.0%", "20.0%", "20.0%", "50.0%"]
    assert (
        "lateral maneuver accuracy on validation 0.850, majority class 'keep' 0.850 (no better)"
        in text
    )
    assert (
        "longitudinal maneuver accuracy on validation 0.999, majority class 'normal' 0.990" in text
    )
    assert "0.990 (no better)" not in text and "xdg-open" in text
    worse = dict(results, model={"rmse_m": rmse(0.3, 0.6, 1.3, 2.1, 4.4), "samples": 800})
    assert "10.0 % worse than CV at 5 s" in demo.report(worse, splits, tmp_path, [])
