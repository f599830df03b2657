"""Saved config records carry a format version and are migrated when they are read."""

from __future__ import annotations

import dataclasses
import json

import pytest

from cdstraj_jax.config import (
    ADDED_KEYS,
    CONFIG_FORMAT,
    FORMAT_1_NULLS,
    Config,
    from_dict,
    migrate,
    to_dict,
    to_record,
)
from cdstraj_jax.errors import InputError
from cdstraj_jax.training.runs import prepare_workdir, read_config


def format_1(cfg: Config) -> dict:
    """``cfg``'s ``config.json`` as the code before format 2 wrote it: no ``"format"``, and
    ``null`` for the keys whose default it took."""
    d = to_dict(cfg)
    for section, key in FORMAT_1_NULLS:
        d[section][key] = None
    return d


def test_a_format_1_record_reads_as_the_default_config(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps(format_1(Config())))
    assert read_config(tmp_path) == Config()
    assert from_dict(format_1(Config())) == Config()
    assert "format" not in migrate(format_1(Config()))


def test_a_format_1_record_keeps_the_values_it_set():
    cfg = Config(
        train=dataclasses.replace(Config().train, checkpoint_selection="last", seed=7),
        diffusion=dataclasses.replace(Config().diffusion, timestep_spacing="leading"),
    )
    old = to_dict(cfg)
    for section, key in FORMAT_1_NULLS:
        if old[section][key] == getattr(getattr(Config(), section), key):
            old[section][key] = None
    assert from_dict(old) == cfg


def test_a_record_round_trips_with_its_format(tmp_path):
    cfg = dataclasses.replace(
        Config(),
        name="x",
        train=dataclasses.replace(Config().train, early_stopping_against="stage_best"),
    )
    record = to_record(cfg)
    assert record["format"] == CONFIG_FORMAT == 2 and list(record)[0] == "format"
    assert from_dict(json.loads(json.dumps(record))) == cfg
    prepare_workdir(tmp_path / "run", cfg, resume=False)
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved == record and read_config(tmp_path / "run") == cfg


def test_an_old_workdir_is_the_same_config_and_its_record_is_rewritten(tmp_path):
    # A run made before format 2, resumed with the same config: not "another config".
    (tmp_path / "config.json").write_text(json.dumps(format_1(Config())))
    (tmp_path / "checkpoints" / "last" / "5").mkdir(parents=True)
    prepare_workdir(tmp_path, Config(), resume=True)
    assert json.loads((tmp_path / "config.json").read_text()) == to_record(Config())
    other = dataclasses.replace(Config(), train=dataclasses.replace(Config().train, seed=1))
    with pytest.raises(InputError, match=r"another config \('train.seed': 0 there, 1 now"):
        prepare_workdir(tmp_path, other, resume=True)


@pytest.mark.parametrize(("version", "match"), [(3, "newer than"), ("2", "not a version")])
def test_a_record_of_an_unknown_format_is_refused(tmp_path, version, match):
    (tmp_path / "config.json").write_text(json.dumps({**to_dict(Config()), "format": version}))
    with pytest.raises(InputError, match=match):
        read_config(tmp_path)


def test_a_workdir_without_a_record_says_so(tmp_path):
    with pytest.raises(InputError, match="not a training workdir"):
        read_config(tmp_path)
    (tmp_path / "config.json").write_text("{")
    with pytest.raises(InputError, match="not a readable run config"):
        read_config(tmp_path)


def test_a_record_that_predates_a_key_is_a_run_of_its_old_behaviour(tmp_path):
    """A cached run written before a key existed compares equal to today's config with the
    key at its old behaviour (no "another config"), and unequal to the key set otherwise."""
    from cdstraj_jax.experiments.runs import is_cached

    record = to_record(Config())
    for section, key in ADDED_KEYS:
        del record[section][key]
    assert from_dict(record) == Config()
    for (section, key), value in ADDED_KEYS.items():
        assert migrate(record)[section][key] == value == getattr(getattr(Config(), section), key)
    path = tmp_path / "F-s0.json"
    path.write_text(json.dumps({"config": record}))
    assert is_cached(path, to_dict(Config()))
    other = dataclasses.replace(
        Config(), model=dataclasses.replace(Config().model, residual_increments=True)
    )
    with pytest.raises(SystemExit):
        is_cached(path, to_dict(other))
