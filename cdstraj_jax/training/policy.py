"""Which checkpoint a run keeps as its best, and when it stops early.

Two selections (``train.checkpoint_selection``): ``"val"`` keeps the checkpoint of the lowest
validation ``train.best_metric``; ``"last"`` keeps the newest epoch's (no held-out split picks
it, as a refit on train + val). Under ``"val"``, ``train.early_stopping_patience``
validations without a new best stop the run; what counts as one is
``train.early_stopping_against`` (the best over all stages, or the stage's own best) and
``train.early_stopping_per_stage`` (whether a new stage restarts the count).

The count and the stage's best are saved in every checkpoint's metadata
(:meth:`Selection.meta`), so a resumed run stops where an uninterrupted one would.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

from cdstraj_jax.config import Config
from cdstraj_jax.config_rules import CHECKPOINT_SELECTIONS, EARLY_STOPPING_AGAINST
from cdstraj_jax.errors import InputError
from cdstraj_jax.training.checkpoint import Checkpointer

__all__ = ["CHECKPOINT_SELECTIONS", "EARLY_STOPPING_AGAINST", "LAST_METRIC", "Selection"]

LAST_METRIC = "-step"
"""The best checkpoint's ranking under ``checkpoint_selection="last"``: minus its step, so the
newest epoch's is always the lowest and the checkpointer keeps it."""


@dataclasses.dataclass
class Selection:
    """The best-checkpoint and early-stopping policy of a run, and its running counts.

    Attributes:
        best_metric: the validation metric that ranks checkpoints (lower is better).
        select_last: ``checkpoint_selection == "last"``.
        patience: ``train.early_stopping_patience`` (None: never stop early).
        per_stage: a new stage restarts the count (``train.early_stopping_per_stage``).
        against_stage: a validation must beat its stage's best, not the overall best.
        stale: validations since the last one that reset the count.
        stage_best: the best validation so far in the current stage (``inf``: none yet).
    """

    best_metric: str
    select_last: bool
    patience: int | None
    per_stage: bool
    against_stage: bool
    stale: int = 0
    stage_best: float = math.inf

    @classmethod
    def of(cls, cfg: Config) -> Selection:
        """The policy of ``cfg``.

        Raises:
            InputError: early stopping under ``checkpoint_selection="last"``.
        """
        tc = cfg.train
        select_last = tc.checkpoint_selection == "last"
        if select_last and tc.early_stopping_patience is not None:
            raise InputError(
                None,
                f"train.early_stopping_patience: value {tc.early_stopping_patience} with "
                "train.checkpoint_selection 'last' (no validation picks the checkpoint; use null)",
            )
        return cls(
            best_metric=tc.best_metric,
            select_last=select_last,
            patience=tc.early_stopping_patience,
            per_stage=tc.early_stopping_per_stage,
            against_stage=tc.early_stopping_against == "stage_best",
        )

    def meta(self) -> dict:
        """The counts as a checkpoint's metadata stores them."""
        best = self.stage_best if math.isfinite(self.stage_best) else None
        return {"stale": self.stale, "stage_best": best}

    def resume(self, meta: dict) -> None:
        """The counts of a checkpoint's metadata (one that holds none restarts them)."""
        self.stale = int(meta.get("stale", 0))
        if meta.get("stage_best") is not None:
            self.stage_best = float(meta["stage_best"])

    def new_stage(self) -> None:
        """A stage begins: its best starts afresh, and (per stage) the count.

        The NLL stage changes the objective, and its first epoch usually scores worse than the
        MSE stage's best; counting those validations against the new stage would stop it
        before its σ has trained.
        """
        self.stage_best = math.inf
        if self.per_stage:
            self.stale = 0

    def epoch_end(
        self,
        ckpt: Checkpointer,
        step: int,
        state,
        meta: Callable[[], dict],
        *,
        validate: bool,
        metric: float | None,
        last_epoch: bool,
    ) -> bool:
        """Saves an epoch's end (the best, if it is one, and the newest checkpoint) and says
        whether the run stops early.

        Args:
            ckpt: the run's checkpointer.
            step: the steps taken.
            state: the train state to save.
            meta: the checkpoint metadata now (called after the counts change where they do).
            validate: this epoch end is a validation epoch.
            metric: the validation's ``best_metric`` (None where it was not scored).
            last_epoch: no epoch follows (so nothing is left to stop).
        """
        if self.select_last:
            # Every epoch's end replaces the best, so an interrupted run still has its newest
            # epoch to evaluate.
            ckpt.save_best(step, state, meta(), -float(step), LAST_METRIC)
            ckpt.save(step, state, meta())
            return False
        if not validate:
            return False
        if metric is not None and math.isfinite(metric):
            new_best = ckpt.save_best(step, state, meta(), metric, self.best_metric)
            new_stage_best = metric < self.stage_best
            self.stage_best = min(self.stage_best, metric)
            reset = new_stage_best if self.against_stage else new_best
            self.stale = 0 if reset else self.stale + 1
        # After the count's update, so that a resume from here counts it.
        ckpt.save(step, state, meta())
        return self.patience is not None and self.stale >= self.patience and not last_epoch
