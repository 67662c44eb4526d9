"""Data parallelism through jax.sharding: one mesh axis 'data', batch sharded on it, parameters replicated.

The same code runs on 1 CPU, several GPUs or several hosts. For several hosts,
launch one process per host with the usual coordinator environment
(``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``, or a
SLURM / Cloud TPU environment that ``jax.distributed.initialize()`` detects);
``maybe_initialize_distributed`` calls it when one is set. Each process feeds its
slice of the global batch (``local_slice``). BatchNorm statistics are computed by
XLA over the whole sharded batch (a global mean), as on one device. Parameters and
optimizer state are replicated; Orbax saves them once. Process 0 alone writes
run.json, metrics.jsonl, TensorBoard and the derived lists, and shows progress
(``is_primary``); the test is tests/integration/test_multihost.py.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from distillpose_jax.infra.errors import UserError

DATA_AXIS = "data"


class DistributedSetupError(UserError):
    """The multi-process environment variables are inconsistent."""


def maybe_initialize_distributed() -> bool:
    """``jax.distributed.initialize`` when the environment names a multi-process run; True when it did.

    ``JAX_COORDINATOR_ADDRESS`` (host:port of process 0), ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` are
    passed on as they are (JAX itself reads only the address); under SLURM or on a Cloud TPU pod JAX detects
    all three. Must run before anything touches a JAX backend, so it never asks JAX for the process count.
    CPU processes exchange their collectives through gloo (the CPU client's default is none).
    """
    env = os.environ
    address = env.get("JAX_COORDINATOR_ADDRESS", "")
    count, pid_text = env.get("JAX_NUM_PROCESSES", ""), env.get("JAX_PROCESS_ID", "")
    if pid_text and not count:
        raise DistributedSetupError(f"JAX_PROCESS_ID={pid_text!r} is set without JAX_NUM_PROCESSES: give both (the "
                                    "process count and this process's id, 0 <= id < count) or neither")
    if count:  # an id outside the count is refused even for one process: it names the wrong run
        try:
            n = int(count)
            pid = int(pid_text) if pid_text else 0 if n == 1 else int("no id")
        except ValueError:
            raise DistributedSetupError(f"JAX_NUM_PROCESSES={count!r} and JAX_PROCESS_ID={pid_text!r} must both be "
                                        "integers (0 <= id < count)") from None
        if n < 1 or not 0 <= pid < n:
            raise DistributedSetupError(f"JAX_PROCESS_ID={pid} is outside 0..{n - 1} (JAX_NUM_PROCESSES={n})")
    multi = count not in ("", "1")
    if multi and not address:
        raise DistributedSetupError(f"JAX_NUM_PROCESSES={env.get('JAX_NUM_PROCESSES')!r} and JAX_PROCESS_ID="
                                    f"{env.get('JAX_PROCESS_ID')!r} name a multi-process run, but JAX_COORDINATOR_ADDRESS "
                                    "(host:port of process 0) is not set")
    explicit = address and env.get("JAX_NUM_PROCESSES", "1") != "1"
    ntasks = env.get("SLURM_NTASKS", "1") or "1"
    if env.get("SLURM_JOB_ID") and not ntasks.isdigit():
        raise DistributedSetupError(f"SLURM_NTASKS={ntasks!r} must be a whole number of tasks")
    detected = env.get("SLURM_JOB_ID") and int(ntasks) > 1 or env.get("TPU_WORKER_HOSTNAMES")
    if not (explicit or detected) or jax.distributed.is_initialized():
        return False
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    timeout = coordinator_timeout()
    if explicit:
        try:
            n, pid = int(env["JAX_NUM_PROCESSES"]), int(env.get("JAX_PROCESS_ID", ""))
        except ValueError:
            raise DistributedSetupError(f"JAX_NUM_PROCESSES={env.get('JAX_NUM_PROCESSES')!r} and JAX_PROCESS_ID="
                             f"{env.get('JAX_PROCESS_ID')!r} must both be integers (0 <= id < count)") from None
        if not 0 <= pid < n:
            raise DistributedSetupError(f"JAX_PROCESS_ID={pid} is outside 0..{n - 1} (JAX_NUM_PROCESSES={n})")
        host, port = coordinator_host_port(address)
        if pid != 0:  # process 0 serves the coordinator; the others wait for it, with progress, then say so
            wait_for_coordinator(host, port, timeout)
        watchdog = abort_watchdog(timeout, n)  # JAX aborts the interpreter where the others never join
        watchdog.start()
        try:
            jax.distributed.initialize(address, num_processes=n, process_id=pid, initialization_timeout=int(timeout))
        finally:
            watchdog.cancel()
    else:
        jax.distributed.initialize(initialization_timeout=int(timeout))
    return True


def coordinator_timeout() -> float:
    """``DISTILLPOSE_COORDINATOR_TIMEOUT_S`` (default 120): how long a process waits for the coordinator."""
    raw = os.environ.get("DISTILLPOSE_COORDINATOR_TIMEOUT_S", "120")
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not (value > 0 and value < 1e6):
        raise DistributedSetupError(f"DISTILLPOSE_COORDINATOR_TIMEOUT_S={raw!r} must be a positive number of seconds")
    return value


def coordinator_host_port(address: str) -> tuple[str, int]:
    """(host, port) of ``JAX_COORDINATOR_ADDRESS``, refused in one line unless it is host:port."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DistributedSetupError(f"JAX_COORDINATOR_ADDRESS={address!r} must be host:port (the port of process 0's "
                                    "coordinator, e.g. host0:12345)")
    return host.strip("[]"), int(port)


def wait_for_coordinator(host: str, port: int, timeout: float) -> None:
    """Until the coordinator accepts a connection, at most ``timeout`` s, a line every 10 s; then one error line
    naming the address (instead of JAX's silent wait and its abort with a C++ stack)."""
    import socket
    import sys
    import time

    start, said = time.monotonic(), 0.0
    while True:
        try:
            with socket.create_connection((host, port), timeout=2.0) as conn:
                if not speaks_http2(conn):
                    raise DistributedSetupError(f"{host}:{port} (JAX_COORDINATOR_ADDRESS) answers, but not as JAX's "
                                                "coordinator (a gRPC server): is the port another service's?")
                return
        except OSError:
            pass
        waited = time.monotonic() - start
        if waited >= timeout:
            raise DistributedSetupError(f"the coordinator {host}:{port} (JAX_COORDINATOR_ADDRESS) did not answer within "
                                        f"{timeout:g} s; is process 0 running there? (DISTILLPOSE_COORDINATOR_TIMEOUT_S "
                                        "sets the wait)")
        if waited - said >= 10.0:
            said = waited
            print(f"waiting for the coordinator {host}:{port}: {waited:.0f} of {timeout:g} s", file=sys.stderr, flush=True)
        time.sleep(0.5)


HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])  # + an empty SETTINGS frame


def speaks_http2(conn) -> bool:
    """Whether the server on ``conn`` answers HTTP/2's preface with a SETTINGS frame, as every gRPC server (JAX's
    coordination service among them) does: a port of another service would make JAX abort with a C++ stack."""
    try:
        conn.settimeout(5.0)
        conn.sendall(HTTP2_PREFACE)
        head = b""
        while len(head) < 9:
            chunk = conn.recv(9 - len(head))
            if not chunk:
                return False
            head += chunk
    except OSError:
        return False
    return head[3] == 4  # the frame type of the server's first frame: SETTINGS


def abort_watchdog(timeout: float, n: int):
    """A timer that ends process 0 with one line shortly before JAX's own initialisation timeout, which aborts the
    interpreter with a C++ stack (exit 134) when fewer than ``n`` processes joined; cancelled once they have."""
    import sys
    import threading

    def expire():
        print(f"error: JAX_COORDINATOR_ADDRESS: fewer than the {n} processes of JAX_NUM_PROCESSES joined within "
              f"{timeout:g} s; start the others with the same address (DISTILLPOSE_COORDINATOR_TIMEOUT_S sets the wait)",
              file=sys.stderr, flush=True)
        os._exit(2)

    timer = threading.Timer(max(timeout - 2.0, timeout * 0.9), expire)
    timer.daemon = True
    return timer


# What a fresh process's environment must not inherit from the caller's: the multi-process and device settings.
_PROCESS_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "JAX_PLATFORMS", "XLA_FLAGS")


def clean_environment(base=None, **extra) -> dict:
    """A copy of ``base`` (default ``os.environ``) on the CPU without the caller's multi-process and device
    settings, plus ``extra``; the compilation cache and everything else are kept."""
    env = {k: v for k, v in (os.environ if base is None else base).items() if k not in _PROCESS_VARS}
    env.update(JAX_PLATFORMS="cpu", **extra)
    return env


def free_port() -> int:
    """A TCP port on the loopback interface that was free a moment ago (for a local coordinator)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch_local_hosts(cmd: list[str], num_processes: int = 2, base_env=None, outputs=None) -> list:
    """Start ``cmd`` ``num_processes`` times on this machine as that many hosts of one run: a loopback
    coordinator, one CPU device each, ``JAX_PROCESS_ID`` 0 .. n-1 (what ``maybe_initialize_distributed``
    reads). ``outputs``: one open file per process for its stdout and stderr (default: discarded). Returns the
    ``subprocess.Popen`` objects; the caller waits."""
    import subprocess

    port = free_port()
    outputs = outputs or [subprocess.DEVNULL] * num_processes
    return [subprocess.Popen(cmd, stdout=outputs[pid], stderr=subprocess.STDOUT,
                             env=clean_environment(base_env, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                                                   JAX_NUM_PROCESSES=str(num_processes), JAX_PROCESS_ID=str(pid)))
            for pid in range(num_processes)]


def is_primary() -> bool:
    """Process 0: the one that writes run.json, metrics, TensorBoard, derived lists and progress."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process reaches the same named point (no-op in a single process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def host_get(tree):
    """``jax.device_get`` that also works on arrays spread over several processes: a replicated array is read
    from this process's own copy, a sharded one gathered from all processes."""
    def get(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return jax.device_get(x)
        if x.is_fully_replicated:
            return np.asarray(x.addressable_data(0))
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    return jax.tree_util.tree_map(get, tree)


def make_mesh(devices=None) -> Mesh:
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), (DATA_AXIS,))


def describe_devices(devices=None) -> str:
    """One line for the start of a run: backend, device kind and count, and device memory where reported."""
    devices = devices if devices is not None else jax.devices()
    # memory stats exist only for this process's own devices
    d = next((x for x in devices if x.process_index == jax.process_index()), devices[0])
    line = f"{d.platform} {getattr(d, 'device_kind', '')} x{len(devices)}"
    if jax.process_count() > 1:
        line += f" over {jax.process_count()} processes (this is process {jax.process_index()})"
    limit = (d.memory_stats() or {}).get("bytes_limit") if hasattr(d, "memory_stats") else None
    return line + (f", {limit / 2**30:.1f} GiB each" if limit else "")


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def replicate(tree, shardings):
    """A tree this process computed (the same values on every process) -> global arrays laid out as
    ``shardings`` (a matching tree): ``device_put`` in one process, each process's own copies in several."""
    if jax.process_count() == 1:
        return jax.device_put(tree, shardings)

    def put(x, sharding):
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(put, tree, shardings)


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
