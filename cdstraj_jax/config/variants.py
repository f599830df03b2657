"""Configs derived from a config: the paper's ablations and the train + val refit."""

from __future__ import annotations

import dataclasses

from cdstraj_jax.config.sections import Config
from cdstraj_jax.errors import InputError

ABLATIONS: dict[str, dict[str, bool]] = {
    "A": {"use_diffusion": False},
    "B": {"use_temporal_encoder": False},
    "C": {"use_spatial_encoder": False},
    "D": {"use_st_fusion": False},
    "E": {"use_maneuver_decoder": False},
    "F": {},
    "G": {"use_temporal_encoder": False, "use_st_fusion": False},
}
"""The paper's ablation table: Models A–E each drop one component; F is the full model.

G is not in the paper: it drops both components that mix the history steps across time (the
temporal LSTM of B and the ST fusion of D), to test whether either alone does their job.
"""


def ablation(cfg: Config, model: str) -> Config:
    """``cfg`` with the model switches of ablation ``model`` (``"A"`` … ``"F"``) applied.

    Raises:
        InputError: an unknown model letter.
    """
    if model not in ABLATIONS:
        raise InputError(None, f"unknown ablation {model!r} (known: {sorted(ABLATIONS)})")
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **ABLATIONS[model]))


def refit(cfg: Config) -> Config:
    """``cfg`` trained as a final model on train + val: the validation scenes of
    ``data.split_scenes`` join the training split, the last checkpoint is the one evaluated
    (``train.checkpoint_selection="last"``) and nothing stops early. The recipe (epochs,
    learning rate, ...) is the one chosen on validation; the test split is unchanged.

    Raises:
        InputError: ``data.split_scenes`` is not set (a hashed split has no fixed list to move)
            or lists no validation scene.
    """
    split = cfg.data.split_scenes
    if split is None:
        raise InputError(None, "refit: data.split_scenes is null (needs a fixed scene list)")
    listed = {name: tuple(scenes) for name, scenes in split}
    val = listed.get("val", ())
    if not val:
        raise InputError(None, "refit: data.split_scenes lists no 'val' scene to train on")
    listed["train"] = listed.get("train", ()) + val
    listed["val"] = ()
    return dataclasses.replace(
        cfg,
        name=f"{cfg.name}-refit",
        data=dataclasses.replace(cfg.data, split_scenes=tuple(listed.items())),
        train=dataclasses.replace(
            cfg.train, checkpoint_selection="last", early_stopping_patience=None
        ),
    )
