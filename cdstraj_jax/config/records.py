"""A config as a saved record (a run's ``config.json``) and back, across record formats.

:func:`to_record` writes today's format (:data:`CONFIG_FORMAT`), :func:`migrate` reads any
earlier one, :func:`from_dict` rebuilds the dataclasses and :func:`config_diff` names the keys
where two records differ.
"""

from __future__ import annotations

import dataclasses
import json
import typing

from cdstraj_jax.config.sections import Config
from cdstraj_jax.errors import InputError


def to_dict(cfg) -> dict:
    """A JSON-ready dict of a config dataclass."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=list))


CONFIG_FORMAT = 2
"""The format of a saved config record (:func:`to_record`), which :func:`migrate` reads back.

* 1 (a record without ``"format"``): five keys were ``null`` where the code took their
  default (:data:`FORMAT_1_NULLS`).
* 2: every key holds its value.
"""
FORMAT_1_NULLS = {
    ("diffusion", "timestep_spacing"): "trailing",
    ("diffusion", "prediction"): "eps",
    ("train", "checkpoint_selection"): "val",
    ("train", "early_stopping_against"): "best",
    ("train", "init_from_checkpoint"): "best",
}
"""What a ``null`` of these format-1 keys meant (the values of format 2, fixed here even if a
default changes)."""
ADDED_KEYS = {
    ("model", "residual_increments"): False,
}
"""Keys added after records were written, with the value that is the behaviour of a record
without them (fixed here even if a default changes): a cached run of the code before a key
existed is a run of this value, not of another config."""


def to_record(cfg: Config) -> dict:
    """What a saved record holds of a config (a run's ``config.json``): :func:`to_dict` with
    ``"format": CONFIG_FORMAT`` first. :func:`from_dict` reads it back."""
    return {"format": CONFIG_FORMAT, **to_dict(cfg)}


def migrate(record: dict) -> dict:
    """A saved config record of any format as a :func:`to_dict` dict of today's (without its
    ``"format"``): format 1's ``null`` keys get the value they meant, and a key the record
    predates (:data:`ADDED_KEYS`) the value that was its behaviour.

    Raises:
        InputError: the record's format is not an integer, or newer than this code's.
    """
    d = {k: v for k, v in record.items() if k != "format"}
    version = record.get("format", 1)
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise InputError(None, f"config record: format {version!r} is not a version number")
    if version > CONFIG_FORMAT:
        raise InputError(
            None,
            f"config record: format {version} is newer than this cdstraj-jax's "
            f"({CONFIG_FORMAT}); upgrade it to read this run",
        )
    if version < 2:
        for (section, key), value in FORMAT_1_NULLS.items():
            if isinstance(d.get(section), dict) and d[section].get(key, value) is None:
                d[section] = {**d[section], key: value}
    for (section, key), value in ADDED_KEYS.items():
        if isinstance(d.get(section), dict) and key not in d[section]:
            d[section] = {**d[section], key: value}
    return d


def from_dict(d: dict, cls=None):
    """Rebuilds a config dataclass from :func:`to_dict`'s output (lists become tuples); a
    whole :class:`Config` from a saved record of any format too (:func:`migrate`).

    Raises:
        InputError: a key that the dataclass does not have, or a record of an unknown format.
    """
    cls = Config if cls is None else cls
    if cls is Config:
        d = migrate(d)
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise InputError(None, f"config key '{unknown[0]}' does not exist in {cls.__name__}")
    kwargs = {}
    for k, v in d.items():
        typ = hints[k]
        if dataclasses.is_dataclass(typ):
            kwargs[k] = from_dict(v, typ)
        else:
            kwargs[k] = _to_tuple(v) if isinstance(v, list) else v
    return cls(**kwargs)


def config_diff(a: dict, b: dict, prefix: str = "") -> dict[str, tuple]:
    """``{"dotted.key": (a_value, b_value)}`` for every leaf where two config dicts differ."""
    out = {}
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out.update(config_diff(va, vb, f"{prefix}{k}."))
        elif va != vb:
            out[f"{prefix}{k}"] = (va, vb)
    return out


def _to_tuple(v):
    return tuple(_to_tuple(x) for x in v) if isinstance(v, list) else v
