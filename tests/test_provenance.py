"""cdstraj_jax.provenance: what results records say about where they were measured."""

from __future__ import annotations

import os
import platform

import jax
import numpy as np

from cdstraj_jax import provenance


def test_machine_names_architecture_cpu_model_and_cores():
    m = provenance.machine()
    assert m.startswith(platform.machine() + ", ")
    assert m.endswith(f", {os.cpu_count()} CPU cores")
    model = provenance.cpu_model()
    assert model and model in m
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            assert model in f.read()


def test_software_reports_the_installed_versions():
    v = provenance.software()
    assert v["jax"] == jax.__version__ and v["numpy"] == np.__version__
    assert v["python"] == platform.python_version()
    assert set(provenance.PACKAGES) <= set(v)
