"""Loading a config file and applying ``--set key=value`` overrides.

The files in ``configs/`` build a config with ``get_config()`` (:func:`load_config`); the CLI's
``--set`` overrides go through :func:`override`, which parses each value as its field's type
and rejects keys that do not exist.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import typing

from cdstraj_jax.config.records import _to_tuple
from cdstraj_jax.config.sections import Config
from cdstraj_jax.errors import InputError


def _coerce(value: str, typ, key: str):
    origin = typing.get_origin(typ)
    if set(typing.get_args(typ)) == {str, type(None)}:
        return None if value.lower() in ("null", "none") else value
    if typ is bool:
        if value.lower() in ("1", "true", "yes"):
            return True
        if value.lower() in ("0", "false", "no"):
            return False
        raise InputError(None, f"--set {key}={value}: not a boolean")
    try:
        if typ is int:
            return int(value)
        if typ is float:
            return float(value)
        if typ is str:
            return value
        parsed = json.loads(value)
    except (ValueError, json.JSONDecodeError):
        raise InputError(None, f"--set {key}={value}: cannot parse as {typ}") from None
    if origin is tuple or isinstance(parsed, list):
        return _to_tuple(parsed)
    return parsed


def override(cfg, assignments: list[str] | dict):
    """Returns ``cfg`` with dotted-key overrides applied (``"data.hist_len=16"``).

    Raises:
        InputError: a key does not exist, a value does not parse, or (for a
            :class:`Config`) a value breaks its rule (:mod:`cdstraj_jax.config_rules`).
    """
    items = assignments.items() if isinstance(assignments, dict) else []
    if not isinstance(assignments, dict):
        items = []
        for a in assignments:
            if "=" not in a:
                raise InputError(None, f"--set {a}: expected key=value")
            k, v = a.split("=", 1)
            items.append((k.strip(), v.strip()))
    for key, value in items:
        cfg = _set(cfg, key.split("."), value, key)
    if isinstance(cfg, Config):
        from cdstraj_jax.config_rules import validate

        validate(cfg)
    return cfg


def _set(obj, parts, value, key):
    fields = {f.name: f for f in dataclasses.fields(obj)}
    if parts[0] not in fields:
        raise InputError(None, f"config key '{key}' does not exist (known: {sorted(fields)})")
    hints = typing.get_type_hints(type(obj))
    if len(parts) == 1:
        new = _coerce(value, hints[parts[0]], key) if isinstance(value, str) else value
        return dataclasses.replace(obj, **{parts[0]: new})
    child = getattr(obj, parts[0])
    if not dataclasses.is_dataclass(child):
        raise InputError(None, f"config key '{key}': '{parts[0]}' is not a section")
    return dataclasses.replace(obj, **{parts[0]: _set(child, parts[1:], value, key)})


def load_config(path: str | os.PathLike, overrides=(), *, kind: type = Config):
    """Loads ``get_config()`` from a config file in ``configs/`` and applies overrides.

    Args:
        kind: the dataclass ``get_config()`` must return: :class:`Config` for the model
            commands, :class:`~cdstraj_jax.data.sim_scenario.SimConfig` for a simulated scenario
            (``configs/sumo_*.py``), whose fields the overrides then name.

    Raises:
        InputError: a missing file, no ``get_config()``, a config of another kind, an unknown
            key or a value that does not parse.
    """
    if not os.path.exists(path):
        raise InputError(path, "config file does not exist")
    spec = importlib.util.spec_from_file_location("cdstraj_config", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except SyntaxError as e:
        raise InputError(path, f"line {e.lineno}: {e.msg}") from None
    except Exception as e:  # the file's own code failed: one line, not its traceback
        raise InputError(path, f"cannot load ({type(e).__name__}: {e})") from None
    if not hasattr(module, "get_config"):
        raise InputError(path, "config file defines no get_config()")
    try:
        cfg = module.get_config()
    except Exception as e:
        raise InputError(path, f"get_config() failed ({type(e).__name__}: {e})") from None
    if not isinstance(cfg, kind):
        what = "model Config" if kind is Config else kind.__name__
        raise InputError(path, f"get_config() returns a {type(cfg).__name__}, not a {what}")
    return override(cfg, list(overrides))
