"""Data parallelism through jax.sharding: one mesh axis 'data', batch sharded on it, parameters replicated.

The same code runs on 1 CPU, several GPUs or several hosts. For several hosts,
launch one process per host with the usual coordinator environment
(``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``, or a
SLURM / Cloud TPU environment that ``jax.distributed.initialize()`` detects);
``maybe_initialize_distributed`` calls it when one is set. Each process feeds its
slice of the global batch. BatchNorm statistics are computed by XLA over the
whole sharded batch (a global mean), as on one device.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"


def maybe_initialize_distributed() -> None:
    env = ("JAX_COORDINATOR_ADDRESS", "SLURM_JOB_ID", "TPU_WORKER_HOSTNAMES")
    if any(os.environ.get(k) for k in env) and jax.process_count() == 1 and os.environ.get("JAX_NUM_PROCESSES", "1") != "1":
        jax.distributed.initialize()


def make_mesh(devices=None) -> Mesh:
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), (DATA_AXIS,))


def describe_devices(devices=None) -> str:
    """One line for the start of a run: backend, device kind and count, and device memory where reported."""
    devices = devices if devices is not None else jax.devices()
    d = devices[0]
    line = f"{d.platform} {getattr(d, 'device_kind', '')} x{len(devices)}"
    limit = (d.memory_stats() or {}).get("bytes_limit") if hasattr(d, "memory_stats") else None
    return line + (f", {limit / 2**30:.1f} GiB each" if limit else "")


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharded(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(DATA_AXIS))


def check_batch_size(batch_size: int, mesh: Mesh, what: str = "batch_size") -> None:
    n = mesh.devices.size
    if batch_size % n:
        raise ValueError(f"{what} = {batch_size} must be a multiple of the {n} devices in the mesh")


def local_slice(global_batch: int) -> slice:
    """The rows of a global batch that this process feeds."""
    per = global_batch // jax.process_count()
    return slice(jax.process_index() * per, (jax.process_index() + 1) * per)


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Host numpy batch (this process's rows) -> global arrays sharded on the data axis."""
    sharding = batch_sharded(mesh)
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in batch.items()}
