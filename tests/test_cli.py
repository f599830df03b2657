"""The ``cdstraj`` command: subcommands, help, exit status 2 on bad input, nothing partial."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from cdstraj_jax.cli import build_parser, main
from cdstraj_jax.data.schema import write_tracks
from tests.conftest import build_tracks, straight_agent


def test_every_subcommand_has_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name in sub.choices:
        with pytest.raises(SystemExit) as e:
            main([name, "--help"])
        assert e.value.code == 0


def test_console_entry_point_runs():
    out = subprocess.run(
        [sys.executable, "-m", "cdstraj_jax.cli", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "convert" in out.stdout and "windows" in out.stdout


@pytest.fixture
def tracks_file(tmp_path):
    agents = [straight_agent(a, x0=10.0 * a, frames=range(0, 90), lane=2) for a in range(1, 4)]
    path = tmp_path / "tracks.parquet"
    write_tracks(build_tracks(agents), path)
    return path


def test_windows_then_inspect(tmp_path, tracks_file, capsys):
    out = tmp_path / "samples"
    assert (
        main(
            [
                "windows",
                str(tracks_file),
                "--out",
                str(out),
                "--set",
                "data.split_fractions=[1,0,0]",
                "--json",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    assert summary["splits"]["train"]["samples"] > 0
    assert main(["inspect", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["window"]["hist_len"] == 16
    assert main(["inspect", str(tracks_file), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["agents"] == 3
    # A second run refuses to overwrite.
    assert main(["windows", str(tracks_file), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def test_unknown_config_key_exits_2(tmp_path, tracks_file, capsys):
    rc = main(["windows", str(tracks_file), "--out", str(tmp_path / "o"), "--set", "data.nope=1"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert "config key 'data.nope' does not exist" in err and "\n" not in err
    assert not (tmp_path / "o").exists()


def test_a_simulation_config_is_not_a_model_config(tmp_path, tracks_file, capsys):
    from pathlib import Path

    sim_cfg = Path(__file__).resolve().parents[1] / "configs" / "sumo_us101.py"
    out = tmp_path / "o"
    assert main(["windows", str(tracks_file), "--out", str(out), "--config", str(sim_cfg)]) == 2
    err = capsys.readouterr().err.strip()
    assert "sumo_us101.py" in err and "SimConfig, not a model Config" in err and "\n" not in err
    assert not out.exists()


@pytest.mark.parametrize("fmt", ["commonroad", "ngsim"])
def test_bad_input_file_exits_2_and_writes_nothing(tmp_path, capsys, fmt):
    if fmt == "commonroad":
        pytest.importorskip("commonroad")
    bad = tmp_path / "bad.txt"
    bad.write_text("")
    out = tmp_path / "tracks.parquet"
    assert main(["convert", fmt, str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert str(bad) in err and len(err.splitlines()) == 1
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["bad.txt"]


def test_unknown_format_and_missing_input(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["convert", "nope", "x", "--out", str(tmp_path / "o.parquet")])
    assert e.value.code == 2
    assert (
        main(
            [
                "convert",
                "ngsim",
                str(tmp_path / "missing.txt"),
                "--out",
                str(tmp_path / "o.parquet"),
            ]
        )
        == 2
    )
    assert "no such file" in capsys.readouterr().err


def test_convert_real_commonroad(tmp_path, commonroad_ngsim, capsys):
    out = tmp_path / "peach.parquet"
    rc = main(
        ["convert", "commonroad", str(commonroad_ngsim / "peachtree"), "--out", str(out), "--json"]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["scenes"] == 6 and out.exists()


def test_inspect_names_the_bad_line_of_a_runs_metrics_log(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"train": {"mse_epochs": 1, "nll_epochs": 1}}))
    good = {"kind": "epoch", "epoch": 1, "stage": "mse", "step": 3, "val_rmse_mean_m": 2.5}
    (run / "metrics.jsonl").write_text(json.dumps(good) + "\n{not json\n")
    assert main(["inspect", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert "metrics.jsonl" in err and "line 2: not JSON" in err and len(err.splitlines()) == 1
    (run / "metrics.jsonl").write_text(json.dumps(good) + "\n")
    assert main(["inspect", str(run), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["best"]["val_rmse_mean_m"] == 2.5 and s["epochs_run"] == 1 and s["stopped_early"]


def test_json_output_never_holds_bare_nan():
    """A diverged model's NaN RMSE is printed as null: the output stays valid JSON."""
    import json

    import numpy as np

    from cdstraj_jax.cli import strict_json

    text = strict_json({"rmse_m": {"1s": np.float64("nan"), "5s": 2.5}, "x": [float("inf")]})
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"rmse_m": {"1s": None, "5s": 2.5}, "x": [None]}


def test_inspect_is_readable_and_json_on_request(tracks_file, capsys):
    assert main(["inspect", str(tracks_file)]) == 0
    text = capsys.readouterr().out
    assert "agents: 3" in text and "duration_s:\n  total_agent_s: " in text
    assert not text.lstrip().startswith("{")
    # four significant digits, never a float's sixteen
    assert all(len(tok) < 9 for tok in text.replace(",", " ").split() if tok[0].isdigit())
    assert main(["inspect", str(tracks_file), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["agents"] == 3


def test_summary_format_rounds_and_nests():
    from cdstraj_jax.data.pipeline import format_summary

    text = format_summary(
        {"rows": 1234567, "f": 0.123456789, "big": 12345.678, "ok": True, "none": None,
         "nested": {"a": [1, 2.5]}, "runs": [{"n": 1}, {"n": 2}]}
    )  # fmt: skip
    assert text.splitlines() == [
        "rows: 1,234,567",
        "f: 0.1235",
        "big: 12,345.7",
        "ok: yes",
        "none: -",
        "nested:",
        "  a: 1, 2.5",
        "runs:",
        "  - n: 1",
        "  - n: 2",
    ]


def test_version_and_defaults_in_help(capsys):
    from cdstraj_jax import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"cdstraj-jax {__version__}"
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: test)" in text and "(default: best)" in text and "(default: 0)" in text


def test_a_demo_directory_given_as_a_run_names_its_run(tmp_path):
    demo = tmp_path / "demo"
    (demo / "train").mkdir(parents=True)
    (demo / "train" / "config.json").write_text("{}")
    (demo / "results.json").write_text("{}")
    (demo / "samples").mkdir()
    from cdstraj_jax.errors import InputError
    from cdstraj_jax.evaluation.evaluate import load_run

    with pytest.raises(InputError) as e:
        load_run(demo)
    msg = str(e.value)
    assert msg.startswith(f"{demo}: not a training workdir (no config.json) but a demo directory")
    assert msg.endswith(f"its run is {demo / 'train'}")
