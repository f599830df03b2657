"""torch, ``torch.nn.functional`` and ``torch.nn``, or stand-ins without torch.

torch is an optional benchmark dependency: without it the peer's modules still load (their
classes derive from ``object``) and ``benchmarks/torch_cdstraj.py`` says why it skips.
"""

from __future__ import annotations

try:
    import torch
    import torch.nn.functional as F
    from torch import nn
except ImportError:  # an optional benchmark dependency: main() says so and exits 0
    torch = F = None

    class nn:  # noqa: N801 - lets the class definitions load without torch
        Module = object


__all__ = ["F", "nn", "torch"]
