"""Unusable config values are refused in one line, before any work; every shipped config passes."""

from pathlib import Path

import pytest

from cdstraj_jax import cli
from cdstraj_jax.config import Config, load_config, override
from cdstraj_jax.config_rules import RULES, validate
from cdstraj_jax.errors import InputError

CONFIGS = sorted(Path("configs").glob("*.py"))

BAD = [
    ("data.hist_len", "0"),
    ("data.hist_len", "1"),
    ("data.fut_len", "0"),
    ("data.t0_stride", "0"),
    ("data.min_fut_len", "26"),
    ("data.grid_cell_m", "-1"),
    ("model.cv_lookback_frames", "16"),
    ("diffusion.beta_end", "1e-5"),
    ("diffusion.sampler_steps", "101"),
    ("diffusion.train_units", "1"),
    ("train.batch_size", "0"),
    ("train.batch_size", "-4"),
    ("train.mse_epochs", "-1"),
    ("train.learning_rate", "nan"),
    ("train.learning_rate", "inf"),
    ("train.learning_rate", "0"),
    ("train.mirror_prob", "1.5"),
    ("train.early_stopping_patience", "0"),
]


@pytest.mark.parametrize("key, value", BAD)
def test_a_bad_value_is_refused_naming_the_key_and_value(key, value):
    with pytest.raises(InputError, match=rf"config key '{key}': value .* \(must be"):
        override(Config(), [f"{key}={value}"])


def test_no_epochs_at_all_is_refused():
    with pytest.raises(InputError, match="mse_epochs \\+ nll_epochs >= 1"):
        override(Config(), ["train.mse_epochs=0", "train.nll_epochs=0"])


@pytest.mark.parametrize("path", [p for p in CONFIGS if not p.name.startswith("sumo_")], ids=str)
def test_every_shipped_config_passes(path):
    validate(load_config(path))


def test_every_rule_names_a_real_key():
    cfg = Config()
    for key, _, _ in RULES:
        obj = cfg
        for part in key.split("."):
            obj = getattr(obj, part)  # AttributeError for a stale rule


def test_the_cli_refuses_before_any_work(tmp_path, capsys):
    code = cli.main(
        [
            "train",
            "--config",
            "configs/demo.py",
            "--workdir",
            str(tmp_path / "w"),
            "--data",
            str(tmp_path),
            "--set",
            "train.batch_size=0",
        ]  # fmt: skip
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "train.batch_size" in err[0]
    assert not (tmp_path / "w").exists()


def test_a_config_file_with_a_syntax_error_is_one_line(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def get_config(:\n    pass\n")
    with pytest.raises(InputError, match=r"bad.py: line 1: "):
        load_config(bad)
    worse = tmp_path / "worse.py"
    worse.write_text("import not_a_module_anywhere\n")
    with pytest.raises(InputError, match=r"cannot load \(ModuleNotFoundError"):
        load_config(worse)
