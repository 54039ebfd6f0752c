"""The one engine for parallel work: Ray, started locally on demand or joined by address.

Every parallel job of the project goes through here: the demo's and the sweeps'
simulated trials (:func:`run_actors`, on actors that each hold their own service and
PyBullet client: :class:`~cds_service.experiments.trial.TrialWorker`), and the
benchmarks' and ``cds learn``'s fits (:func:`mapper`, plain Ray tasks).

Where it runs:

- by default, a local Ray instance started on the first call, with one CPU per core
  and nothing to set up (no dashboard);
- with ``address`` (``--address`` on the command line) or ``RAY_ADDRESS``, a running
  cluster (``ray start --head`` and ``ray start --address HEAD:PORT`` on the workers):
  the same code, every node's CPUs.

:class:`LocalCluster` starts such a cluster of separate nodes on this machine (the
tests' and ``cds bench cluster``'s).

Nothing is lost: a trial that raises comes back as a row with its error, and a worker
process that dies (killed, out of memory) is restarted by Ray and its trial run again.
The physics client is made inside each worker and never leaves it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "init",
    "cluster_cpus",
    "mapper",
    "run_actors",
    "LocalCluster",
    "TRIAL_RETRIES",
]

#: How often a trial whose worker process died is run again (on the restarted worker).
TRIAL_RETRIES = 3


def _ray():
    # Token authentication, said (Ray reads it at import): a node of ours asks every other for the
    # token, and Ray does not warn on each start that it chose it by default.
    os.environ.setdefault("RAY_AUTH_MODE", "token")
    try:
        import ray
    except ImportError as exc:  # the sweep extra
        raise RuntimeError("parallel runs need Ray: pip install 'cds_service[sweep]'") from exc
    return ray


def init(address: str | None = None, num_cpus: int | None = None) -> None:
    """Connect to Ray once per process: ``address`` (or ``RAY_ADDRESS``), else a local instance.

    A local instance gets ``num_cpus`` CPUs (default: the cores this process may use).
    Called again, it keeps the connection it has.
    """
    ray = _ray()
    if ray.is_initialized():
        return
    address = address or os.environ.get("RAY_ADDRESS") or None
    # Each worker's numpy on one thread: a trial is one CPU, and a second BLAS thread per
    # worker would only fight the next worker for its core.
    env = {"env_vars": {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}}
    if address:
        # A cluster of ours on this machine (LocalCluster: its nodes at LOOPBACK): the driver joins on it too.
        loopback = {"_node_ip_address": LOOPBACK} if _host(address) == LOOPBACK else {}
        ray.init(address=address, runtime_env=env, log_to_driver=False, logging_level=logging.WARNING, **loopback)
    else:
        if num_cpus is None:
            num_cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        # "local": a new instance of our own, never one a past `ray start` left on this machine; its
        # node address on loopback, so that its GCS, raylet and workers talk on loopback only.
        ray.init(
            address="local",
            num_cpus=num_cpus,
            include_dashboard=False,
            runtime_env=env,
            log_to_driver=False,
            logging_level=logging.WARNING,  # not "Started a local Ray instance." on every run
            _node_ip_address=LOOPBACK,
        )


#: The node address of every Ray this project starts on one machine (local runs, tests, benchmarks).
#: A loopback address, but not 127.0.0.1: Ray 2.60 turns 127.0.0.1 (and "localhost") given as a node
#: address into the machine's own address (``resolve_ip_for_localhost``), any other it keeps.
LOOPBACK = "127.0.0.2"


def _host(address: str) -> str:
    """The host of a Ray address (``host:port``, ``ray://host:port``)."""
    return address.split("://", 1)[-1].rsplit(":", 1)[0].strip("[]")


def cluster_cpus() -> int:
    """The CPUs of every node Ray can use (after :func:`init`)."""
    return max(1, int(_ray().cluster_resources().get("CPU", 1)))


def mapper(
    cpus: float = 1.0,
    address: str | None = None,
    num_cpus: int | None = None,
    progress: Callable[[int, int], None] | None = None,
):
    """A ``map(fn, items)`` that runs each call as a Ray task, results in the items' order.

    ``fn`` must be importable (a module-level function) and its arguments picklable. The
    returned callable is what the core's parallel steps take (``map_fn=``), so the core
    itself never imports Ray. ``address`` and ``num_cpus`` are :func:`init`'s (Ray starts
    on the first call); ``progress(done, total)`` is called as results come in.
    """

    def run(fn: Callable, items: Iterable) -> list:
        items = list(items)
        if not items:
            return []
        init(address, num_cpus)
        ray = _ray()
        remote = ray.remote(num_cpus=cpus, max_retries=TRIAL_RETRIES)(fn)
        refs = [remote.remote(x) for x in items]
        index = {r: i for i, r in enumerate(refs)}
        out: list[Any] = [None] * len(refs)
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for r in ready:
                out[index[r]] = ray.get(r)
            if progress is not None:
                progress(len(refs) - len(pending), len(refs))
        return out

    return run


def run_actors(
    actor: type,
    args: tuple,
    tasks: list,
    *,
    method: str = "run",
    group: Callable[[Any], Any] | None = None,
    address: str | None = None,
    cpus: float = 1.0,
    workers: int | None = None,
    lost: Callable[[BaseException], Any] | None = None,
) -> Iterator[tuple[int, Any]]:
    """Run ``actor(*args).method(task)`` for every task on a pool of Ray actors; yield ``(index, result)``.

    One actor per ``cpus`` CPUs of the cluster (or ``workers``), each given its next task
    when it returns one: the next in order, preferring one of the same ``group`` as its
    last (an actor that keeps state per group, a simulation rig per mode, say, rebuilds it
    less). An actor whose process dies is restarted, built again from ``args`` (they go
    with every task: Ray keeps a task's arguments for its retry, not an actor's creation
    arguments, ray-project/ray#53727), and its task run again, up to
    :data:`TRIAL_RETRIES` times; after that ``lost(exc)`` is its result (the
    exception is raised without ``lost``). The actors are closed (their ``close`` method,
    when they have one) and stopped at the end, also when the caller stops early.
    """
    if not tasks:
        return
    init(address)
    ray = _ray()
    n = min(workers or max(1, int(cluster_cpus() // cpus)), len(tasks))
    host = ray.remote(num_cpus=cpus, max_restarts=-1, max_task_retries=TRIAL_RETRIES)(_Host)
    # The arguments travel with every task, not with the actor's creation: an actor's creation
    # arguments in the object store are not kept for its restart (ray-project/ray#53727), a task's
    # are. A restarted actor builds ``actor(*args)`` again from the next task it is given.
    shared = ray.put(tuple(args))
    actors = [host.remote(actor, method) for _ in range(n)]
    todo = _Queue(tasks, group or (lambda _t: None))
    running: dict = {}
    try:
        for a in actors:
            if todo:
                i = todo.take(None)
                running[a.run.remote(shared, tasks[i])] = (i, a)
        while running:
            ready, _ = ray.wait(list(running), num_returns=1)
            i, a = running.pop(ready[0])
            try:
                out = ray.get(ready[0])
            except Exception as exc:  # the actor died more often than it may be restarted
                if lost is None:
                    raise
                out = lost(exc)
            if todo:
                j = todo.take(i)
                running[a.run.remote(shared, tasks[j])] = (j, a)
            yield i, out
    finally:
        _stop(actors, closing=hasattr(actor, "close"))


class _Host:
    """One pool actor: ``actor(*args)``, built from the first task's ``args``, runs every task's ``method``."""

    def __init__(self, actor: type, method: str):
        self._actor, self._method, self._obj = actor, method, None

    def run(self, args: tuple, task):
        if self._obj is None:
            self._obj = self._actor(*args)
        return getattr(self._obj, self._method)(task)

    def close(self) -> None:
        close = getattr(self._obj, "close", None)
        if close is not None:
            close()


class _Queue:
    """The tasks not yet given out, in order; :meth:`take` prefers one of the group the last one was of."""

    def __init__(self, tasks: list, key: Callable[[Any], Any]):
        self._tasks, self._key = tasks, key
        self._todo = list(range(len(tasks)))

    def __bool__(self) -> bool:
        return bool(self._todo)

    def take(self, last: int | None) -> int:
        if last is not None:
            want = self._key(self._tasks[last])
            for pos, j in enumerate(self._todo):
                if self._key(self._tasks[j]) == want:
                    return self._todo.pop(pos)
        return self._todo.pop(0)


def _stop(actors: list, closing: bool) -> None:
    """Close the actors (their ``close``, when ``closing``), then stop them, whatever state they are in."""
    ray = _ray()
    if closing:
        try:
            ray.get([a.close.remote() for a in actors], timeout=30)
        except Exception:  # an actor that is gone or stuck: killed below
            pass
    for a in actors:
        ray.kill(a, no_restart=True)


class LocalCluster:
    """A Ray cluster of separate nodes on this machine, as ``ray start`` makes one (tests, benchmarks).

    The head node starts on a loopback port; :meth:`add_node` starts another node that
    joins it, each with its own CPUs, raylet and worker processes, exactly as a second
    machine would join. Every node runs with ``RAY_AUTH_MODE=token`` (the nodes share
    ``~/.ray/auth_token``; without it a second node is refused). Used as a context
    manager, every node is stopped at the end (its process group; ``ray stop`` would stop
    every Ray on the machine).

    Args:
        port: The head's port (a free loopback port by default).
        cpus: The head node's CPUs.
    """

    def __init__(self, port: int | None = None, cpus: int = 1):
        self.port = port or _free_port()
        self.address = f"{LOOPBACK}:{self.port}"
        self.env = dict(os.environ, RAY_AUTH_MODE="token")
        self.env.pop("RAY_ADDRESS", None)
        self._nodes: list[subprocess.Popen] = []
        self._start(["--head", "--port", str(self.port), "--include-dashboard=false"], cpus)
        deadline = time.monotonic() + 120
        while not _listening(self.port):
            if self._nodes[0].poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"the Ray head on port {self.port} did not start")
            time.sleep(0.2)

    def _start(self, args: list[str], cpus: int) -> None:
        ray_bin = str(Path(sys.executable).with_name("ray"))
        cmd = [ray_bin, "start", *args, "--node-ip-address", LOOPBACK, "--num-cpus", str(cpus), "--block"]
        self._nodes.append(
            subprocess.Popen(cmd, env=self.env, start_new_session=True, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        )  # fmt: skip

    def add_node(self, cpus: int = 1) -> None:
        """Start one more node on this machine that joins the head (see :meth:`wait_for`)."""
        self._start(["--address", self.address], cpus)

    def wait_for(self, nodes: int, timeout_s: float = 120.0) -> None:
        """Wait until ``nodes`` nodes are alive (asked by a driver of its own, so any process may wait)."""
        probe = (
            "import sys, time, ray\n"
            "ray.init(address=sys.argv[1], log_to_driver=False, _node_ip_address=sys.argv[3])\n"
            "while sum(1 for n in ray.nodes() if n.get('Alive')) < int(sys.argv[2]):\n"
            "    time.sleep(0.2)\n"
        )
        try:
            subprocess.run([sys.executable, "-c", probe, self.address, str(nodes), LOOPBACK], env=self.env, check=True,
                           timeout=timeout_s, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        except (subprocess.SubprocessError, OSError) as exc:
            raise RuntimeError(f"the local Ray cluster at {self.address} did not reach {nodes} live nodes") from exc

    def close(self, grace_s: float = 3.0) -> None:
        """Stop every node: SIGTERM to each node's processes (newest first), SIGKILL after ``grace_s``.

        The raylets and their workers go at the SIGTERM; a node's ``ray start --block`` and
        its GCS may take half a minute more over it, which a throw-away cluster need not wait.
        """
        for p in reversed(self._nodes):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in self._nodes:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
        self._nodes.clear()

    def __enter__(self) -> LocalCluster:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex((LOOPBACK, port)) == 0
