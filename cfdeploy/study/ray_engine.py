"""Ray, the engine of the sweeps and of ``cfdeploy bench --address``: a local instance, or a cluster's head.

Ray is the ``sweep`` extra's (``pip install -e '.[sweep]'``) and is imported
only here and in ``cfdeploy.study.sweep.driver``, inside their functions: nothing
that flies or simulates imports it. Ray is kept offline and quiet: no usage
statistics, no dashboard, the workers' logs left in Ray's session directory.
A local instance listens on the loopback only.

Every worker must import the same cfdeploy as the driver: the driver's own
source tree is put first on the workers' ``PYTHONPATH`` (on a cluster, the
nodes need cfdeploy and its extras installed, and the same paths for the
files a job reads: the shipped models, a sweep's output directory).
"""

from __future__ import annotations

import contextlib
import importlib.util
import ipaddress
import logging
import os
import socket
from pathlib import Path
from typing import Any, Iterator

from cfdeploy.runtime.errors import BadInput

SWEEP_EXTRA = "pip install -e '.[sweep]'"
LOCAL_OBJECT_STORE_BYTES = 128 * 1024**2  # the jobs pass small dicts: the store needs little
ADDRESS_TIMEOUT_S = 5.0
GCS_CONNECT_TRIES = 3
CLUSTER_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"  # 0: every Ray address on this host is 127.0.0.1


def missing_extra(name: str) -> BadInput:
    return BadInput(f"this needs the sweep extra ({SWEEP_EXTRA}): {name} is missing")


def require_ray(search: bool = False) -> None:
    """BadInput naming the missing module of the sweep extra (found, not imported: cheap)."""
    for name in ("ray", *(("optuna",) if search else ())):
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            raise missing_extra(name)


def cpu_count() -> int:
    """The CPUs this process may run on (its affinity where the system has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def check_address(address: str) -> None:
    """BadInput unless ``address`` is HOST:PORT (or ``auto``) and, for HOST:PORT, something answers there."""
    if address == "auto":
        return
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise BadInput(f"--address: {address!r} is not HOST:PORT (a Ray head's GCS address, e.g. 127.0.0.1:6379)")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=ADDRESS_TIMEOUT_S):
            pass
    except OSError as exc:
        raise BadInput(f"--address: no Ray head answers at {address} ({exc.strerror or exc.__class__.__name__})") from None


def _is_loopback(address: str) -> bool:
    host = address.rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _source_root() -> str:
    import cfdeploy

    return str(Path(cfdeploy.__file__).resolve().parents[1])


@contextlib.contextmanager
def ray_session(address: str | None, cpus: int | None = None) -> Iterator[Any]:
    """``ray`` connected to the cluster at ``address``, or to a fresh local instance of ``cpus`` CPUs; shut down after."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    if address is not None:
        check_address(address)
    # Ray swaps 127.0.0.1 (a local instance's, or a head's on this host) for the host's outward address unless told
    # there is no cluster beyond this host: its switch is read from the environment as ray is imported.
    loopback = address is None or _is_loopback(address)
    os.environ[CLUSTER_SWITCH] = "0" if loopback else "1"
    import ray
    import ray._private.ray_constants as ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = not loopback  # where ray was imported before (a test run): the same switch

    python_path = os.pathsep.join(p for p in (_source_root(), os.environ.get("PYTHONPATH", "")) if p)
    common = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR,
                  runtime_env={"env_vars": {"PYTHONPATH": python_path, "RAY_USAGE_STATS_ENABLED": "0",
                                            CLUSTER_SWITCH: os.environ[CLUSTER_SWITCH]}})
    if address is None:
        ray.init(address="local", num_cpus=cpus, object_store_memory=LOCAL_OBJECT_STORE_BYTES, _node_ip_address="127.0.0.1",
                 **common)
    else:
        # Something that answers at the address but is not a Ray head: a few tries, not Ray's twenty of 35 s each.
        os.environ.setdefault("RAY_gcs_server_port_wait_time_s", str(GCS_CONNECT_TRIES))
        try:
            ray.init(address=address, **common)
        except (ConnectionError, RuntimeError) as exc:
            raise BadInput(f"--address: cannot join the Ray cluster at {address} ({' '.join(str(exc).split())[:200]})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def cluster_cpus(ray: Any) -> int:
    """The CPUs of the cluster ``ray`` is connected to."""
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def run_tasks(ray: Any, function: Any, items: list[Any], done: Any = None) -> list[Any]:
    """``function(item)`` for every item as a Ray task of one CPU; results in the items' order.

    ``done(index, result)`` is called as each task finishes, in the order they finish.
    """
    remote = ray.remote(num_cpus=1, max_retries=0)(function)
    refs = [remote.remote(item) for item in items]
    index = {ref: i for i, ref in enumerate(refs)}
    results: list[Any] = [None] * len(refs)
    pending = list(refs)
    while pending:
        finished, pending = ray.wait(pending, num_returns=1)
        for ref in finished:
            try:
                results[index[ref]] = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:
                raise exc.as_instanceof_cause() from None
            if done is not None:
                done(index[ref], results[index[ref]])
    return results
