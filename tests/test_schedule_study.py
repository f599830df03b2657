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


def test_a_plugin_file_defines_a_sampler_that_samplers_names(tmp_path):
    from cdstraj_jax import diffusion
    from cdstraj_jax.config import Config, override
    from cdstraj_jax.errors import InputError

    plugin = tmp_path / "my_samplers.py"
    plugin.write_text(
        "from cdstraj_jax import diffusion\n\n"
        "def ddim_half(steps, spacing):\n"
        "    return diffusion.DDIM(steps=steps, eta=0.5, spacing=spacing)\n\n"
        "NOT_A_SAMPLER = dict\n"
    )
    entries = [("ddim_half", 10, "leading"), ("ddpm", 100, "trailing")]
    modules = schedules.load_plugins([str(plugin)], entries)
    s = schedules.make_sampler("ddim_half", 10, "leading", modules)
    assert isinstance(s, diffusion.DDIM) and (s.steps, s.eta, s.spacing) == (10, 0.5, "leading")
    # a built-in name samples with the scored run's eta (DDIM only)
    cfg = override(Config(), ["diffusion.eta=0.3"])
    s = schedules.make_sampler("ddim", 5, "trailing", modules, cfg)
    assert (s.steps, s.eta, s.spacing) == (5, 0.3, "trailing")
    s = schedules.make_sampler("ddpm_beta", 100, "trailing", modules, cfg)
    assert s == diffusion.DDPM(steps=100, variance="beta")
    for name, msg in (("nope", "not a built-in sampler"), ("NOT_A_SAMPLER", "not a sampler")):
        with pytest.raises(InputError, match=msg):
            schedules.load_plugins([str(plugin)], [(name, 10, "trailing")])


def test_an_unknown_sampler_is_refused_before_any_training(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        schedules.main(["--out", str(tmp_path), "--samplers", "nope:3"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "--samplers nope:3:trailing: not a" in err[0]
    assert not list(tmp_path.iterdir())
