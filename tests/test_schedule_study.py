"""benchmarks/schedules.py --protocol scratch: each schedule's model trained under it from the
start (its own file, so that its two trainings run beside tests/test_reproduce.py's)."""

from __future__ import annotations

import pytest

from tests.helpers import load_script

schedules = load_script("schedules")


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
