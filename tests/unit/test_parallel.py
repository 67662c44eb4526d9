"""parallel: each process's slice of the global batch, the coordinator environment, host reads."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distillpose_jax.infra import parallel


@pytest.mark.parametrize("processes", [1, 2, 4])
@pytest.mark.parametrize("batch", [4, 8, 32])
def test_local_slices_cover_the_global_batch_once(monkeypatch, processes, batch):
    rows = []
    for pid in range(processes):
        monkeypatch.setattr(jax, "process_index", lambda pid=pid: pid)
        monkeypatch.setattr(jax, "process_count", lambda: processes)
        rows.extend(range(batch)[parallel.local_slice(batch)])
    assert rows == list(range(batch))  # in order, none twice, none dropped


def test_no_coordinator_environment_means_no_initialisation(monkeypatch):
    for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "SLURM_JOB_ID", "TPU_WORKER_HOSTNAMES"):
        monkeypatch.delenv(k, raising=False)
    called = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda *a, **k: called.append(1))
    assert parallel.maybe_initialize_distributed() is False and not called
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "127.0.0.1:1234")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "1")  # one process: nothing to coordinate
    monkeypatch.setenv("SLURM_JOB_ID", "7")
    monkeypatch.setenv("SLURM_NTASKS", "1")
    assert parallel.maybe_initialize_distributed() is False and not called


@pytest.mark.parametrize("count, pid, message", [
    ("2", "5", "JAX_PROCESS_ID=5 is outside 0..1 (JAX_NUM_PROCESSES=2)"),
    ("2", "", "JAX_NUM_PROCESSES='2' and JAX_PROCESS_ID='' must both be integers (0 <= id < count)"),
    ("two", "0", "JAX_NUM_PROCESSES='two' and JAX_PROCESS_ID='0' must both be integers (0 <= id < count)"),
    ("1", "3", "JAX_PROCESS_ID=3 is outside 0..0 (JAX_NUM_PROCESSES=1)"),  # once trained as a lone process
    ("", "3", "JAX_PROCESS_ID='3' is set without JAX_NUM_PROCESSES: give both (the process count and this process's "
              "id, 0 <= id < count) or neither"),
])
def test_bad_coordinator_environment_is_one_line(monkeypatch, count, pid, message):
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "127.0.0.1:1234")
    monkeypatch.setenv("JAX_NUM_PROCESSES", count)
    monkeypatch.setenv("JAX_PROCESS_ID", pid)
    monkeypatch.setattr(jax.distributed, "is_initialized", lambda: False)
    monkeypatch.setattr(jax.distributed, "initialize", lambda *a, **k: pytest.fail("must not initialise"))
    monkeypatch.setattr(jax.config, "update", lambda *a: None)
    with pytest.raises(ValueError) as e:
        parallel.maybe_initialize_distributed()
    assert str(e.value) == message


def test_coordinator_environment_is_passed_on(monkeypatch):
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "10.0.0.1:1234")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "4")
    monkeypatch.setenv("JAX_PROCESS_ID", "3")
    seen, flags = [], []
    monkeypatch.setattr(jax.distributed, "is_initialized", lambda: False)
    monkeypatch.setattr(jax.distributed, "initialize", lambda *a, **k: seen.append((a, k)))
    monkeypatch.setattr(jax.config, "update", lambda *a: flags.append(a))
    waited = []
    monkeypatch.setattr(parallel, "wait_for_coordinator", lambda *a: waited.append(a))
    assert parallel.maybe_initialize_distributed() is True
    assert seen == [(("10.0.0.1:1234",), {"num_processes": 4, "process_id": 3, "initialization_timeout": 120})]
    assert waited == [("10.0.0.1", 1234, 120.0)]  # a process other than 0 waits for the coordinator first
    assert ("jax_cpu_collectives_implementation", "gloo") in flags


@pytest.mark.parametrize("env, message", [
    ({"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"},
     "JAX_NUM_PROCESSES='2' and JAX_PROCESS_ID='1' name a multi-process run, but JAX_COORDINATOR_ADDRESS (host:port of "
     "process 0) is not set"),
    ({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "abc"}, "SLURM_NTASKS='abc' must be a whole number of tasks"),
    ({"JAX_COORDINATOR_ADDRESS": "host0", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"},
     "JAX_COORDINATOR_ADDRESS='host0' must be host:port (the port of process 0's coordinator, e.g. host0:12345)"),
    ({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1",
      "DISTILLPOSE_COORDINATOR_TIMEOUT_S": "soon"}, "DISTILLPOSE_COORDINATOR_TIMEOUT_S='soon' must be a positive number of seconds"),
])
def test_cluster_settings_that_cannot_work_are_one_line(monkeypatch, env, message):
    for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "SLURM_JOB_ID", "SLURM_NTASKS",
              "TPU_WORKER_HOSTNAMES", "DISTILLPOSE_COORDINATOR_TIMEOUT_S"):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setattr(jax.distributed, "is_initialized", lambda: False)
    monkeypatch.setattr(jax.distributed, "initialize", lambda *a, **k: pytest.fail("must not initialise"))
    monkeypatch.setattr(jax.config, "update", lambda *a: None)
    with pytest.raises(parallel.DistributedSetupError) as e:
        parallel.maybe_initialize_distributed()
    assert str(e.value) == message


def test_an_unreachable_coordinator_is_one_line_after_a_bounded_wait():
    port = parallel.free_port()  # nothing listens there
    with pytest.raises(parallel.DistributedSetupError) as e:
        parallel.wait_for_coordinator("127.0.0.1", port, 1.0)
    assert str(e.value) == (f"the coordinator 127.0.0.1:{port} (JAX_COORDINATOR_ADDRESS) did not answer within 1 s; is "
                            "process 0 running there? (DISTILLPOSE_COORDINATOR_TIMEOUT_S sets the wait)")


def test_host_get_reads_plain_and_replicated_arrays():
    mesh = parallel.make_mesh()
    x = jax.device_put(jnp.arange(6.0), parallel.replicated(mesh))
    out = parallel.host_get({"a": x, "b": 3})
    np.testing.assert_array_equal(out["a"], np.arange(6.0))
    assert out["b"] == 3


def test_clean_environment_drops_the_callers_process_settings_and_keeps_the_rest():
    from distillpose_jax.infra.parallel import clean_environment

    base = {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3", "XLA_FLAGS": "--x",
            "JAX_PLATFORMS": "cuda", "JAX_COMPILATION_CACHE_DIR": "/tmp/c", "PATH": "/bin"}
    env = clean_environment(base, JAX_PROCESS_ID="1")
    assert env == {"JAX_PLATFORMS": "cpu", "JAX_COMPILATION_CACHE_DIR": "/tmp/c", "PATH": "/bin", "JAX_PROCESS_ID": "1"}
    assert base["XLA_FLAGS"] == "--x"  # the caller's copy is untouched


@pytest.mark.parametrize("processes", [1, 2])
def test_replicate_lays_a_tree_out_as_its_shardings_with_the_same_values(monkeypatch, processes):
    # processes=2 takes the multi-process path (each process builds its own copies from its host values) on
    # this process's devices; test_multihost runs it across two real processes.
    monkeypatch.setattr(jax, "process_count", lambda: processes)
    mesh = parallel.make_mesh()
    tree = {"w": jnp.arange(6.0).reshape(2, 3), "step": jnp.asarray(3, jnp.int32)}
    shardings = jax.tree_util.tree_map(lambda _: parallel.replicated(mesh), tree)
    out = parallel.replicate(tree, shardings)
    for k in tree:
        assert out[k].sharding == shardings[k] and out[k].dtype == tree[k].dtype
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(tree[k]))


def test_a_port_that_is_not_a_coordinator_is_one_line():
    """A server that answers but is not JAX's (no HTTP/2 SETTINGS to gRPC's preface): one line, not JAX's abort."""
    import socket
    import threading

    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]

    def serve():
        try:
            while True:
                conn, _ = server.accept()
                with conn:
                    conn.sendall(b"SSH-2.0-OpenSSH_9.2\r\n")
        except OSError:  # the test closed the server
            pass

    threading.Thread(target=serve, daemon=True).start()
    with pytest.raises(parallel.DistributedSetupError) as e:
        parallel.wait_for_coordinator("127.0.0.1", port, 5.0)
    server.close()
    assert str(e.value) == (f"127.0.0.1:{port} (JAX_COORDINATOR_ADDRESS) answers, but not as JAX's coordinator (a gRPC "
                            "server): is the port another service's?")


def test_process_0_alone_ends_with_one_line_before_jax_aborts(tmp_path):
    """JAX_NUM_PROCESSES=2 with only process 0 started: JAX's initialisation times out with a C++ abort (exit 134);
    the watchdog says what is missing in one line and exits 2 first."""
    import subprocess
    import sys

    env = parallel.clean_environment(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{parallel.free_port()}", JAX_NUM_PROCESSES="2",
                                     JAX_PROCESS_ID="0", DISTILLPOSE_COORDINATOR_TIMEOUT_S="6")
    r = subprocess.run([sys.executable, "-c", "from distillpose_jax.infra import parallel; parallel.maybe_initialize_distributed()"],
                       env=env, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2, r.stderr[-2000:]
    assert r.stderr.strip().splitlines()[-1] == ("error: JAX_COORDINATOR_ADDRESS: fewer than the 2 processes of "
                                                 "JAX_NUM_PROCESSES joined within 6 s; start the others with the same "
                                                 "address (DISTILLPOSE_COORDINATOR_TIMEOUT_S sets the wait)")
