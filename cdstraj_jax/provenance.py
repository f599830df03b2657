"""Where a number was measured: the machine and the software, for results records.

XLA compiles for the host CPU's instruction set, so the same commit, seed and library versions
can give different floating-point results on two CPU models (the order and width of its
reductions differ), and a training run amplifies the difference. A record that says only
``x86_64`` cannot tell a reader whether a rerun should match to the bit; these can.
"""

from __future__ import annotations

import os
import platform
from importlib import metadata

PACKAGES = ("jax", "jaxlib", "flax", "optax", "numpy")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else ``platform.processor()``)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine() -> str:
    """``"x86_64, AMD EPYC, 2 CPU cores"``: architecture, CPU model, cores."""
    return f"{platform.machine()}, {cpu_model()}, {os.cpu_count()} CPU cores"


def software() -> dict[str, str]:
    """Versions of the packages that decide the numbers (``"missing"`` where absent)."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out
