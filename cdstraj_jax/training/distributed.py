"""Several training processes (hosts) as one data-parallel run: ``jax.distributed`` set-up and
the few cross-process helpers the training loop needs.

A run of ``P`` processes is one program: every process executes the same train step on the
global batch (each feeding only its own devices' rows of it, as reader
``jax.process_index()`` of the data loader), the state is replicated on every device of every
process, and every process makes the same checkpoint calls in the same order (orbax writes
each array once and synchronises them). :func:`initialize` must run before anything else
touches JAX (before the first array, ``jax.devices()`` included).
"""

from __future__ import annotations

import jax
import numpy as np

CPU_COLLECTIVES = "gloo"
"""The CPU collectives of a multi-process run (``jax_cpu_collectives_implementation``): gloo
over TCP, so that processes on CPUs (as the test on one machine runs) can all-reduce."""


def initialize(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    cpu_collectives: str | None = CPU_COLLECTIVES,
    initialization_timeout: int = 300,
) -> None:
    """Joins this process to a multi-process run (``jax.distributed.initialize``).

    With no arguments JAX reads the cluster from the environment (Slurm, Open MPI, a Cloud
    TPU pod, or ``JAX_COORDINATOR_ADDRESS``); elsewhere give all three, the same
    ``coordinator_address`` and ``num_processes`` to every process and ``process_id``
    ``0 … num_processes − 1``; process 0 serves as the coordinator at that address.

    Args:
        coordinator_address: ``"HOST:PORT"`` of process 0 (e.g. ``"127.0.0.1:12355"`` for
            processes on one machine).
        num_processes: how many processes take part.
        process_id: this process's index.
        cpu_collectives: the CPU collectives implementation to use (``"gloo"``, ``"mpi"``), set
            before the backend starts; ``None`` leaves JAX's setting.
        initialization_timeout: seconds to wait for every process to join.
    """
    if cpu_collectives is not None:
        jax.config.update("jax_cpu_collectives_implementation", cpu_collectives)
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
        initialization_timeout=initialization_timeout,
    )


def is_primary() -> bool:
    """Whether this is process 0, the one that writes logs and prints progress."""
    return jax.process_index() == 0


def global_devices() -> tuple:
    """Every process's devices, process 0's first (each process's in id order): the order of
    the data-parallel mesh, so that process ``p``'s devices hold block ``p`` of the global
    batch, the rows that reader ``p`` of the data loader reads.

    Raises:
        ValueError: the processes have different numbers of devices (the batch is split
            evenly over processes).
    """
    devices = jax.devices()
    if jax.process_count() == 1:
        return tuple(devices)
    devices = sorted(devices, key=lambda d: (d.process_index, d.id))
    counts = {p: sum(d.process_index == p for d in devices) for p in range(jax.process_count())}
    if len(set(counts.values())) != 1:
        raise ValueError(f"processes have different device counts: {counts}")
    return tuple(devices)


def replicate(tree, sharding):
    """``tree`` placed with ``sharding`` (a replicated ``NamedSharding`` over the mesh); every
    process must hold the same values.

    In one process this is ``jax.device_put``. Across processes each leaf is rebuilt from its
    host value (``make_array_from_callback``): in jax 0.10 a ``device_put`` of a committed
    single-device array onto devices of several processes gives an array whose addressable
    shards cannot be read back (orbax fails to save it). Leaves already placed so are kept.
    """
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def place(x):
        if isinstance(x, jax.Array) and x.sharding == sharding:
            return x
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(place, tree)


def local_copy(tree):
    """A replicated ``tree`` as arrays on this process's first device only, for work each
    process does on its own (validation), outside the multi-process program."""
    return jax.tree.map(lambda x: x.addressable_data(0), tree)


def barrier(name: str) -> None:
    """Waits until every process has reached the barrier ``name`` (nothing in one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def any_process(flag: bool) -> bool:
    """Whether ``flag`` is true on any process (a collective: every process must call it), so
    that a signal that reaches only some processes stops them all at the same step."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    flags = multihost_utils.process_allgather(np.asarray([flag], np.int32))
    return bool(np.asarray(flags).any())
