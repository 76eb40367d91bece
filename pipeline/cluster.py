"""Ray, the one cluster engine: joining a cluster (or starting a local Ray), running jobs as
Ray tasks with the process pool's rules, and turning a cluster's failures into errors that
name the node and what is wrong.

Every stage that runs jobs in parallel (simulate's chunks, prevent's parts, sim2real's
reference trials) can run them here with `--executor ray`: the same jobs, the same results in
the same order, so the outputs are the same bytes as with the process pool.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import time
from collections.abc import Callable, Iterator
from itertools import islice
from typing import Any, TypeVar

from pipeline.errors import ParamsError, SimulationError
from pipeline.workers import RETRIES

log = logging.getLogger(__name__)
T = TypeVar("T")

# Seconds to wait for a cluster named by RAY_ADDRESS to answer before giving up.
CONNECT_TIMEOUT_S = 20.0
# Modules a Ray worker needs to run whyfail's jobs; probed on a node whose task fails to import.
NEEDED_MODULES = ("pipeline", "pybullet", "numpy", "mcap")


def import_ray():
    """The ray module, or a ParamsError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ParamsError(
            "--executor ray needs the 'ray' package: pip install 'whyfail[ray]' (or pip install ray)"
        ) from None
    return ray


def _host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of a RAY_ADDRESS such as 10.0.0.1:6379 or ray://head:10001; None for
    `auto`/`local` or an address without a port (Ray resolves those itself)."""
    a = address.strip()
    if "://" in a:
        a = a.split("://", 1)[1]
    a = a.rstrip("/")
    if a in ("", "auto", "local") or ":" not in a:
        return None
    host, _, port = a.rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        raise ParamsError(f"RAY_ADDRESS={address!r}: not an address of the form host:port") from None


def check_address(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """ParamsError naming `address` unless something listens there within `timeout` s
    (Ray itself would retry for minutes with no word)."""
    hp = _host_port(address)
    if hp is None:
        return
    deadline = time.monotonic() + timeout
    last: OSError | None = None
    while True:
        left = deadline - time.monotonic()
        try:
            with socket.create_connection(hp, timeout=max(0.5, min(5.0, left))):
                return
        except OSError as e:
            last = e
        if time.monotonic() + 1.0 > deadline:
            break
        time.sleep(1.0)
    raise ParamsError(
        f"RAY_ADDRESS={address}: no Ray cluster answered at {hp[0]}:{hp[1]} within {timeout:.0f} s "
        f"({type(last).__name__}: {last}); start one (`ray start --head`) or unset RAY_ADDRESS to run a local Ray"
    )


@contextlib.contextmanager
def connected(workers: int = 0) -> Iterator[Any]:
    """Ray, joined to the cluster RAY_ADDRESS names, else a new local instance of `workers`
    CPUs (0: all cores); shut down on exit if this block started it. Yields the ray module."""
    ray = import_ray()
    started = False
    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS", "")
        if address:
            check_address(address)
            try:
                ray.init(log_to_driver=False)  # joins the cluster RAY_ADDRESS names
            except ConnectionError as e:
                raise ParamsError(f"RAY_ADDRESS={address}: cannot join the Ray cluster: {e}") from None
        else:
            # a new local instance (not a cluster `ray start` may have left on this machine)
            kw = {"num_cpus": workers} if workers else {}
            ray.init(address="local", include_dashboard=False, log_to_driver=False, **kw)
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def window(ray: Any, workers: int) -> int:
    """Tasks kept in flight: twice the cluster's CPUs (or twice `workers`, if more)."""
    return max(2 * workers, 2 * int(ray.cluster_resources().get("CPU", 1)))


def _probe(names):
    """(host, [modules that fail to import, with why]) on the worker running it."""
    import importlib
    import socket as s

    out = []
    for n in names:
        try:
            importlib.import_module(n)
        except Exception as e:  # noqa: BLE001 - reported, whatever it is
            out.append(f"{n} ({type(e).__name__}: {e})")
    return s.gethostname(), out


_probe.__module__ = "__main__"  # cloudpickle sends it by value: it runs where whyfail is missing


def missing_on_nodes(ray: Any) -> list[str]:
    """"<modules> on node <ip> (id <node id>, host <host>)" for every alive node whose
    workers cannot import NEEDED_MODULES (one probe task pinned to each node)."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    probes = {}
    for node in ray.nodes():
        if not node.get("Alive"):
            continue
        strategy = NodeAffinitySchedulingStrategy(node["NodeID"], soft=False)
        ref = ray.remote(num_cpus=0, max_retries=0, scheduling_strategy=strategy)(_probe).remote(NEEDED_MODULES)
        probes[ref] = node
    out = []
    for ref, node in probes.items():
        try:
            host, missing = ray.get(ref, timeout=60)
        except Exception as e:  # noqa: BLE001 - the probe itself could not run there
            host, missing = "?", [f"(the probe failed: {type(e).__name__})"]
        if missing:
            out.append(f"{', '.join(missing)} on node {node.get('NodeManagerAddress')} "
                       f"(id {str(node['NodeID'])[:12]}, host {host})")
    return out


def task_error(ray: Any, e: BaseException, what: str) -> BaseException:
    """The error to raise for a Ray task that failed: a missing module on a node becomes a
    SimulationError naming the nodes and the modules; a Python error in the job is the job's
    own exception."""
    cause = getattr(e, "cause", None)
    if isinstance(cause, ImportError) or isinstance(e, ImportError) or "ModuleNotFoundError" in str(e):
        found = missing_on_nodes(ray)
        missing = "; ".join(found) if found else str(cause or e).strip().splitlines()[-1]
        return SimulationError(
            f"{what}: a Ray worker cannot run whyfail's jobs: missing {missing}; install whyfail and its "
            "dependencies (pip install 'whyfail[ray]') on every node of the cluster"
        )
    if isinstance(cause, BaseException):
        return cause
    return e


def map_in_order(
    fn: Callable[..., T], jobs: list[tuple], workers: int = 0, retries: int = RETRIES,
    done: Callable[[int], None] | None = None, what: str = "a job",
) -> Iterator[T]:
    """`fn(*job)` for every job as Ray tasks, yielded in the jobs' order (at most `window`
    tasks in flight). A task whose worker or node dies is retried `retries` times by Ray; after
    that, a SimulationError names the job. `done(i)` is called as job i finishes."""
    with connected(workers) as ray:
        task = ray.remote(num_cpus=1, max_retries=retries)(fn)
        pending = iter(enumerate(jobs))
        running: dict[Any, int] = {task.remote(*job): i for i, job in islice(pending, window(ray, workers))}
        results: dict[int, Any] = {}
        nxt = 0
        try:
            while running:
                ready, _ = ray.wait(list(running), num_returns=1)
                i = running.pop(ready[0])
                for j, job in islice(pending, 1):
                    running[task.remote(*job)] = j
                results[i] = get(ray, ready[0], f"{what} {i}", retries)
                if done:
                    done(i)
                while nxt in results:
                    yield results.pop(nxt)
                    nxt += 1
        finally:
            for ref in running:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)


def get(ray: Any, ref: Any, what: str, retries: int, setting: str = "the command's retries") -> Any:
    """ray.get(ref), with a dead worker or node after `retries` retries, a missing module on a
    node and a Python error in the job each raised as whyfail's own error."""
    dead = (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError, ray.exceptions.ObjectLostError)
    try:
        return ray.get(ref)
    except dead as e:
        raise SimulationError(
            f"{what}: its Ray worker died {retries + 1} times ({type(e).__name__}); gave up after "
            f"{retries} retries ({setting})"
        ) from None
    except ray.exceptions.RayTaskError as e:
        raise task_error(ray, e, what) from None
    except ray.exceptions.RaySystemError as e:
        raise task_error(ray, e, what) from None


class Shipped:
    """A file or folder carried inside a job to a node that may not share this file system:
    its bytes travel with the pickled job, and `path()` on the node writes them once to a
    content-addressed folder under the temporary directory (written whole, then renamed) and
    returns where the file or folder is there."""

    def __init__(self, path: str | os.PathLike):
        from pathlib import Path

        p = Path(path)
        if p.is_dir():
            self.files = {f.relative_to(p).as_posix(): f.read_bytes() for f in sorted(p.rglob("*")) if f.is_file()}
        else:
            self.files = {"": p.read_bytes()}
        self.name = p.name

    def digest(self) -> str:
        import hashlib

        h = hashlib.sha256(self.name.encode() + b"\0")
        for rel, data in sorted(self.files.items()):
            h.update(rel.encode() + b"\0" + data + b"\0")
        return h.hexdigest()[:20]

    def path(self):
        """The shipped file or folder on this node (written on first use)."""
        import tempfile
        from pathlib import Path

        root = Path(tempfile.gettempdir()) / f"whyfail-shipped-{self.digest()}"
        target = root / self.name
        if not root.is_dir():
            tmp = Path(tempfile.mkdtemp(prefix=".whyfail-shipping-", dir=tempfile.gettempdir()))
            for rel, data in self.files.items():
                f = tmp / self.name / rel if rel else tmp / self.name
                f.parent.mkdir(parents=True, exist_ok=True)
                f.write_bytes(data)
            try:
                os.rename(tmp, root)
            except OSError:  # another worker of this node wrote it first: the same bytes
                import shutil

                shutil.rmtree(tmp, ignore_errors=True)
        return target


def local(path_or_shipped: Any):
    """A path as it is, or a Shipped file or folder materialized on this node."""
    return path_or_shipped.path() if isinstance(path_or_shipped, Shipped) else path_or_shipped


def collect_files(folder: str | os.PathLike) -> dict[str, bytes]:
    """Every file under `folder` by its relative path (a job's outputs, sent back to the driver)."""
    from pathlib import Path

    root = Path(folder)
    return {f.relative_to(root).as_posix(): f.read_bytes() for f in sorted(root.rglob("*")) if f.is_file()}
