"""Running counts of a split's samples and the train split's normalisation statistics."""

from __future__ import annotations

import numpy as np

from cdstraj_jax.data.windows import LAT_CLASSES, LON_CLASSES

MOMENT_KEYS = (("hist", "hist_mask"), ("fut", "fut_mask"), ("nbr_hist", "nbr_hist_mask"))


class SplitStats:
    """Counts, maneuver balance, scenes, agents and position moments of a split.

    Additive: the stats of disjoint sample sets :meth:`merge` into the stats of their union
    (the moments are float64 sums, so the order of merging fixes their last bits).
    """

    def __init__(self):
        self.count = 0
        self.lat = np.zeros(len(LAT_CLASSES), np.int64)
        self.lon = np.zeros(len(LON_CLASSES), np.int64)
        self.full_future = 0
        self.scenes: set[str] = set()
        self.agents: set[tuple[str, int]] = set()
        self.moments: dict[str, np.ndarray] = {}

    def add(self, s: dict) -> None:
        """Adds samples (column arrays with a leading ``[n]`` axis)."""
        self.count += len(s["agent_id"])
        self.lat += np.bincount(s["lat_maneuver"], minlength=len(LAT_CLASSES))
        self.lon += np.bincount(s["lon_maneuver"], minlength=len(LON_CLASSES))
        self.full_future += int(s["fut_mask"].all(1).sum())
        scenes = s["scene"].tolist()
        self.scenes.update(scenes)
        self.agents.update(zip(scenes, s["agent_id"].tolist(), strict=True))
        for key, mkey in MOMENT_KEYS:
            x = s[key][s[mkey]].astype(np.float64)
            m = self.moments.setdefault(key, np.zeros((3, 2)))
            m += np.stack([np.full(2, len(x)), x.sum(0), (x**2).sum(0)])

    def merge(self, other: SplitStats) -> None:
        """Adds the stats of samples disjoint from these."""
        self.count += other.count
        self.lat += other.lat
        self.lon += other.lon
        self.full_future += other.full_future
        self.scenes |= other.scenes
        self.agents |= other.agents
        for key, m in other.moments.items():
            self.moments[key] = self.moments.get(key, np.zeros((3, 2))) + m

    def summary(self) -> dict:
        """The manifest's per-split counts."""
        return {
            "samples": self.count,
            "scenes": sorted(self.scenes),
            "agents": len(self.agents),
            "full_future": self.full_future,
            "lat_maneuver": dict(zip(LAT_CLASSES, self.lat.tolist(), strict=True)),
            "lon_maneuver": dict(zip(LON_CLASSES, self.lon.tolist(), strict=True)),
        }

    def normalization(self) -> dict:
        """Per-axis mean and standard deviation of the masked positions, metres."""
        out = {}
        for key, (n, s1, s2) in self.moments.items():
            n = np.maximum(n, 1)
            mean = s1 / n
            std = np.sqrt(np.maximum(s2 / n - mean**2, 0.0))
            out[key] = {"mean": mean.tolist(), "std": std.tolist()}
        return out
