"""Metrics of the paper's tables, accumulated over batches.

RMSE follows the CS-LSTM / STDAN test protocol: for each horizon step, the squared Euclidean
error of the prediction (the most probable maneuver's mode) is summed over valid samples, then
divided by the number of valid samples, then square-rooted::

    RMSE(k) = sqrt( Σ_i m_ik ‖ŷ_ik − y_ik‖² / Σ_i m_ik )

reported at 1, 2, 3, 4, 5 s. NLL is the per-step mixture negative log-likelihood
``−log Σ_m P(m) N(y_k | μ_mk, Σ_mk)`` in nats with positions in metres, averaged the same way.
ADE averages the Euclidean error over all valid steps; FDE is the error at the final step
(5 s) over samples where it is valid. For the diffusion branch, minADE/minFDE take, per
neighbour with a valid future, the best of the K samples.
"""

from __future__ import annotations

import numpy as np

from cdstraj_jax.data.windows import LAT_CLASSES, LON_CLASSES

HORIZONS_S = (1, 2, 3, 4, 5)


def horizon_steps(sample_hz: float, fut_len: int, seconds=HORIZONS_S) -> dict[str, int]:
    """Index into the future axis of each horizon: ``{"1s": 4, ..., "5s": 24}`` at 5 Hz."""
    out = {}
    for s in seconds:
        k = int(round(s * sample_hz)) - 1
        if 0 <= k < fut_len:
            out[f"{s}s"] = k
    return out


class MetricAccumulator:
    """Sums over batches; :meth:`result` gives the JSON-ready metrics.

    Args:
        fut_len: future frames F.
        sample_hz: sample rate (5 Hz).
    """

    def __init__(self, fut_len: int, sample_hz: float):
        self.fut_len, self.sample_hz = fut_len, sample_hz
        z = lambda: np.zeros(fut_len, np.float64)  # noqa: E731
        self.sq, self.n, self.dist = z(), z(), z()
        # per axis of the target's frame (x along its heading at t0, y across, left +)
        self.err_sum = np.zeros((fut_len, 2))
        self.err_sq = np.zeros((fut_len, 2))
        self.nll, self.nll_n = z(), z()
        self.lat_sq = np.zeros((len(LAT_CLASSES), fut_len))
        self.lat_n = np.zeros((len(LAT_CLASSES), fut_len))
        self.lon_sq = np.zeros((len(LON_CLASSES), fut_len))
        self.lon_n = np.zeros((len(LON_CLASSES), fut_len))
        self.samples = 0
        self.nbr_ade = self.nbr_fde = 0.0
        self.nbr_n = self.nbr_fde_n = 0
        self.lat_correct = self.lon_correct = 0
        # maneuver calibration: true-class counts, and per confidence bin (the predicted
        # class's probability, CALIBRATION_BINS equal bins) windows, hits and summed confidence
        self.maneuvers = {
            "lat": _Calibration(len(LAT_CLASSES)),
            "lon": _Calibration(len(LON_CLASSES)),
        }

    def add(
        self,
        *,
        pred,
        fut,
        fut_mask,
        sample_mask,
        lat=None,
        lon=None,
        nll=None,
        lat_pred=None,
        lon_pred=None,
        lat_probs=None,
        lon_probs=None,
    ):
        """Adds one batch.

        Args:
            pred: ``[B, F, 2]`` predicted positions, metres.
            fut: ``[B, F, 2]`` true positions; fut_mask ``[B, F]``; sample_mask ``[B]``.
            lat, lon: ``[B]`` true maneuver classes (for the by-class RMSE).
            nll: ``[B, F]`` per-step negative log-likelihood, nats (optional).
            lat_pred, lon_pred: ``[B]`` predicted classes (for maneuver accuracy).
            lat_probs, lon_probs: ``[B, 3]``, ``[B, 2]`` predicted class probabilities (for
                the maneuvers' calibration and majority shares).
        """
        m = np.asarray(fut_mask, bool) & np.asarray(sample_mask, bool)[:, None]
        err = np.asarray(pred, np.float64) - np.asarray(fut, np.float64)
        err = np.where(m[..., None], err, 0.0)  # absent true positions may hold anything
        sq_axes = err**2
        err2 = sq_axes.sum(-1)  # 0 where masked, so the sums below need no mask
        self.err_sum += err.sum(0)
        self.err_sq += sq_axes.sum(0)
        self.sq += err2.sum(0)
        self.dist += np.sqrt(err2).sum(0)
        self.n += m.sum(0)
        self.samples += int(np.asarray(sample_mask, bool).sum())
        if nll is not None:
            self.nll += np.where(m, np.asarray(nll, np.float64), 0.0).sum(0)
            self.nll_n += m.sum(0)
        valid = np.asarray(sample_mask, bool)
        if lat is not None:
            for c in range(len(LAT_CLASSES)):
                mc = m & (np.asarray(lat) == c)[:, None]
                self.lat_sq[c] += np.where(mc, err2, 0.0).sum(0)
                self.lat_n[c] += mc.sum(0)
            if lat_pred is not None:
                self.lat_correct += int(((np.asarray(lat_pred) == np.asarray(lat)) & valid).sum())
        if lon is not None:
            for c in range(len(LON_CLASSES)):
                mc = m & (np.asarray(lon) == c)[:, None]
                self.lon_sq[c] += np.where(mc, err2, 0.0).sum(0)
                self.lon_n[c] += mc.sum(0)
            if lon_pred is not None:
                self.lon_correct += int(((np.asarray(lon_pred) == np.asarray(lon)) & valid).sum())

        for name, truth, probs in (("lat", lat, lat_probs), ("lon", lon, lon_probs)):
            if truth is not None and probs is not None:
                self.maneuvers[name].add(np.asarray(probs)[valid], np.asarray(truth)[valid])

    def add_neighbours(self, *, samples, nbr_fut, nbr_fut_mask, sample_mask):
        """Adds the diffusion branch's K samples of neighbours' futures.

        Args:
            samples: ``[B, N, K, F, 2]`` metres; nbr_fut ``[B, N, F, 2]``; nbr_fut_mask
                ``[B, N, F]``; sample_mask ``[B]``.
        """
        m = np.asarray(nbr_fut_mask, bool) & np.asarray(sample_mask, bool)[:, None, None]
        d = np.linalg.norm(
            np.asarray(samples, np.float64) - np.asarray(nbr_fut)[:, :, None], axis=-1
        )
        cnt = m.sum(-1)  # [B, N]
        has = cnt > 0
        ade = np.where(m[:, :, None], d, 0.0).sum(-1) / np.maximum(cnt, 1)[:, :, None]
        self.nbr_ade += float(ade.min(-1)[has].sum())
        self.nbr_n += int(has.sum())
        fin = m[..., -1]
        self.nbr_fde += float(d[..., -1].min(-1)[fin].sum())
        self.nbr_fde_n += int(fin.sum())

    def result(self) -> dict:
        steps = horizon_steps(self.sample_hz, self.fut_len)
        safe = lambda s, n: (s / n) if n > 0 else None  # noqa: E731
        rmse = {k: _sqrt(safe(self.sq[i], self.n[i])) for k, i in steps.items()}
        out = {
            "rmse_m": rmse,
            "nll": safe(self.nll.sum(), self.nll_n.sum()),
            "nll_by_horizon": {k: safe(self.nll[i], self.nll_n[i]) for k, i in steps.items()},
            "ade_m": safe(self.dist.sum(), self.n.sum()),
            "fde_m": safe(self.dist[-1], self.n[-1]),
            "samples": self.samples,
            "valid_points_by_horizon": {k: int(self.n[i]) for k, i in steps.items()},
            # The error's two components in the target's frame: its RMSE and its mean (the
            # signed bias: along > 0 is ahead of the true position, across > 0 left of it).
            "rmse_along_m": {
                k: _sqrt(safe(self.err_sq[i, 0], self.n[i])) for k, i in steps.items()
            },
            "rmse_across_m": {
                k: _sqrt(safe(self.err_sq[i, 1], self.n[i])) for k, i in steps.items()
            },
            "bias_along_m": {
                k: _float(safe(self.err_sum[i, 0], self.n[i])) for k, i in steps.items()
            },
            "bias_across_m": {
                k: _float(safe(self.err_sum[i, 1], self.n[i])) for k, i in steps.items()
            },
            "rmse_by_lat_maneuver_m": {
                name: {
                    k: _sqrt(safe(self.lat_sq[c, i], self.lat_n[c, i])) for k, i in steps.items()
                }
                for c, name in enumerate(LAT_CLASSES)
            },
            "rmse_by_lon_maneuver_m": {
                name: {
                    k: _sqrt(safe(self.lon_sq[c, i], self.lon_n[c, i])) for k, i in steps.items()
                }
                for c, name in enumerate(LON_CLASSES)
            },
        }
        if self.nbr_n:
            out["nbr_min_ade_m"] = self.nbr_ade / self.nbr_n
            out["nbr_min_fde_m"] = safe(self.nbr_fde, self.nbr_fde_n)
        if self.lat_correct or self.lon_correct:
            out["lat_accuracy"] = self.lat_correct / max(self.samples, 1)
            out["lon_accuracy"] = self.lon_correct / max(self.samples, 1)
        for name, cal in self.maneuvers.items():
            if cal.total:
                out.update({f"{name}_{k}": v for k, v in cal.result().items()})
        return out


CALIBRATION_BINS = 10
"""Equal-width bins of the predicted class's probability for the maneuvers' calibration."""


class _Calibration:
    """One maneuver head's calibration over batches: the expected calibration error
    ``ECE = Σ_b (n_b / N) |accuracy_b − confidence_b|`` over :data:`CALIBRATION_BINS` bins of
    the predicted class's probability (Guo et al. 2017), its reliability table, and the share
    of the most common true class (the accuracy of always predicting it)."""

    def __init__(self, classes: int):
        self.true_counts = np.zeros(classes, np.int64)
        self.n = np.zeros(CALIBRATION_BINS, np.int64)
        self.hits = np.zeros(CALIBRATION_BINS, np.int64)
        self.conf = np.zeros(CALIBRATION_BINS)

    @property
    def total(self) -> int:
        return int(self.true_counts.sum())

    def add(self, probs: np.ndarray, truth: np.ndarray) -> None:
        """``probs [B, C]`` predicted probabilities, ``truth [B]`` true classes."""
        probs = np.asarray(probs, np.float64)
        truth = np.asarray(truth, np.int64)
        self.true_counts += np.bincount(truth, minlength=len(self.true_counts))
        conf = probs.max(-1)
        hit = probs.argmax(-1) == truth
        b = np.minimum((conf * CALIBRATION_BINS).astype(np.int64), CALIBRATION_BINS - 1)
        self.n += np.bincount(b, minlength=CALIBRATION_BINS)
        self.hits += np.bincount(b, weights=hit, minlength=CALIBRATION_BINS).astype(np.int64)
        self.conf += np.bincount(b, weights=conf, minlength=CALIBRATION_BINS)

    def result(self) -> dict:
        """``majority_share``, ``ece`` and ``reliability`` (per non-empty bin: its range,
        windows, accuracy and mean confidence)."""
        used = self.n > 0
        acc = np.where(used, self.hits / np.maximum(self.n, 1), 0.0)
        conf = np.where(used, self.conf / np.maximum(self.n, 1), 0.0)
        edges = np.linspace(0.0, 1.0, CALIBRATION_BINS + 1)
        return {
            "majority_share": float(self.true_counts.max() / self.total),
            "ece": float(np.sum(self.n / self.total * np.abs(acc - conf))),
            "reliability": [
                {
                    "bin": [float(edges[i]), float(edges[i + 1])],
                    "windows": int(self.n[i]),
                    "accuracy": float(acc[i]),
                    "confidence": float(conf[i]),
                }
                for i in np.flatnonzero(used)
            ],
        }


def _sqrt(x):
    return None if x is None else float(np.sqrt(x))


def _float(x):
    return None if x is None else float(x)
