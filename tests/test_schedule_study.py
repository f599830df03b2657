"""benchmarks/schedules.py --protocol scratch: each schedule's model trained under it from the
start (its own file, so that its two trainings run beside tests/test_reproduce.py's)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from tests.conftest import REPO
from tests.test_reproduce import TINY_SETS

sys.path.insert(0, str(REPO / "benchmarks"))
import reproduce_ngsim  # noqa: E402
import schedules  # noqa: E402


@pytest.mark.slow
def test_schedule_study_trained_from_the_start(tmp_path, commonroad_ngsim, capsys):
    """--protocol scratch: each schedule's model trained under it from its first step."""
    root, doc, png = tmp_path / "sched", tmp_path / "results.md", tmp_path / "scratch.png"
    sets = [a for s in TINY_SETS for a in ("--set", s)]
    argv = ["--protocol", "scratch", "--scratch-out", str(root), "--base", "F-s0"]
    argv += ["--schedules", "linear", "cosine", "--samplers", "ddim:2", "ddpm:3", "ddim:2:leading"]
    # no MSE stage, one NLL epoch: what is tested is the protocol, not how good the models get
    argv += ["--write", str(doc), "--plot", str(png), *sets, "--set", "train.mse_epochs=0"]
    schedules.main(argv)
    for sched in ("linear", "cosine"):
        out = root / sched / "us101"
        rec = json.loads((out / "F-s0.json").read_text())
        assert rec["config"]["diffusion"]["schedule"] == sched
        assert rec["config"]["diffusion"]["clip_x0"] == 5.0
        assert rec["config"]["train"]["init_from"] is None  # trained from the first step
        assert rec["config"]["data"]["t0_stride"] == 20  # --set reached the training
        assert (out / "F-s0.errors.npz").exists()
    cache = root / "F-s0-clip5.0.jsonl"
    rows = [json.loads(x) for x in cache.read_text().splitlines()]
    assert [(r["schedule"], r["method"], r["steps"], r["spacing"]) for r in rows] == [
        ("linear", "ddim", 2, "trailing"),
        ("linear", "ddpm", 3, "trailing"),
        ("linear", "ddim", 2, "leading"),
        ("cosine", "ddim", 2, "trailing"),
        ("cosine", "ddpm", 3, "trailing"),
        ("cosine", "ddim", 2, "leading"),
    ]
    # DDIM-2 of 100 visits steps 99, 49 (trailing) or 50, 0 (leading): other units
    assert rows[2]["nbr_min_fde_m"] != rows[0]["nbr_min_fde_m"]
    assert all(np.isfinite(r["rmse_5s_m"]) and r["nbr_min_fde_m"] < 60.0 for r in rows)
    assert len({r["run_fingerprint"] for r in rows}) == 2  # one per trained model
    text = doc.read_text()
    block = text[text.index(schedules.SCRATCH_BEGIN) : text.index(schedules.SCRATCH_END)]
    rec = json.loads((root / "cosine" / "us101" / "F-s0.json").read_text())
    cos = rec["test"]["best"]["rmse_m"]
    row = next(x for x in block.splitlines() if x.startswith("| cosine | ") and "ddim" not in x)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1:6] == [f"{cos[h]:.2f}" for h in reproduce_ngsim.HORIZONS]
    assert "[" in cells[9] and "[" in cells[10]  # the paired gain over linear, with its interval
    lin = next(x for x in block.splitlines() if x.startswith("| linear | ") and "ddim" not in x)
    assert lin.rstrip().endswith("| – | – |")  # the reference has no gain over itself
    assert "| cosine | ddpm | 3 |" in block and "| cosine | ddim, leading | 2 |" in block
    assert png.stat().st_size > 1000
    # A rerun trains and scores nothing; a row whose run was retrained since (here: its
    # fingerprint edited) is scored again, not reused.
    before = {p: p.stat().st_mtime for p in root.rglob("*.json")}
    stale = [json.loads(x) for x in cache.read_text().splitlines()]
    stale[3]["run_fingerprint"] = "retrained"
    cache.write_text("".join(json.dumps(r) + "\n" for r in stale))
    schedules.main(argv)
    assert {p: p.stat().st_mtime for p in root.rglob("*.json")} == before
    again = [json.loads(x) for x in cache.read_text().splitlines()]
    assert len(again) == 7 and again[6]["schedule"] == "cosine"
    assert (again[6]["method"], again[6]["spacing"]) == ("ddim", "trailing")
    assert again[6]["run_fingerprint"] == rows[3]["run_fingerprint"]
    # A folder whose run was trained under another schedule is refused in one line.
    config = root / "cosine" / "us101" / "runs" / "F-s0" / "config.json"
    cfg = json.loads(config.read_text())
    cfg["diffusion"]["schedule"] = "sigmoid"
    config.write_text(json.dumps(cfg))
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        schedules.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1
    assert "F-s0/config.json" in err[0] and "diffusion.schedule: 'sigmoid'" in err[0]


def test_schedule_study_from_the_start_refuses_a_base_it_cannot_train(tmp_path, capsys):
    argv = ["--protocol", "scratch", "--scratch-out", str(tmp_path), "--base", "Z-s0"]
    with pytest.raises(SystemExit) as e:
        schedules.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "--base Z-s0: --only Z-s0" in err[0]
    assert not list(tmp_path.glob("*/us101"))  # nothing converted or trained
    # An ensemble of the reproduce script is one of its names, but not a model to retrain.
    with pytest.raises(SystemExit) as e:
        schedules.main([*argv[:-1], "F-ens"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "--base F-ens: not a trained run" in err[0]
    assert not list(tmp_path.glob("*/us101"))
    with pytest.raises(SystemExit) as e:  # --set is the scratch protocol's
        schedules.main(["--out", str(tmp_path), "--set", "train.seed=1"])
    assert e.value.code == 2 and "--set applies to --protocol scratch" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("spec", "want"),
    [
        ("ddim:20", ("ddim", 20, "trailing")),
        ("ddim:10:leading", ("ddim", 10, "leading")),
        ("ddpm:100:linspace", ("ddpm", 100, "linspace")),
    ],
)
def test_a_sampler_entry_is_name_steps_and_an_optional_spacing(spec, want):
    assert schedules.sampler_spec(spec) == want


@pytest.mark.parametrize(
    "spec", ["ddim", "ddim:x", ":3", "ddim:0", "ddim:10:uniform", "ddim:10:leading:x"]
)
def test_a_bad_sampler_entry_is_refused_at_parsing(spec, capsys):
    with pytest.raises(SystemExit) as e:
        schedules.main(["--samplers", spec])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"argument --samplers: {spec}: " in err
