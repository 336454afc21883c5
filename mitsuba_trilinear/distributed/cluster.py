"""A Ray cluster for the commands: start a local one or join one, and a pool of worker actors.

:func:`cluster` is a context manager that starts a local cluster (``address=None``,
``workers`` processes) or joins a running one (``"HOST:PORT"`` of ``ray start
--head``, ``"ray://HOST:PORT"`` or ``"auto"``), and shuts Ray down on exit. An
address is first tried with a short TCP connect, since ``ray.init`` may wait a
long time for a cluster that is not there.

:class:`WorkerPool` holds one actor per worker. Each actor switches to the
driver's Mitsuba variant, sets its drjit thread count to its share of its
node's cores and runs ``setup()`` once (e.g. loads a scene); :meth:`WorkerPool.map`
then runs ``task(state, item)`` for many items, one at a time per worker. A task
that raises is tried again (on any worker) up to ``retries`` more times; a worker
process that dies is restarted by Ray (``max_restarts``), which runs ``setup``
again. Every failed try is reported to ``on_retry``, and an item that fails on its
last try raises :class:`TaskFailed` naming the item, the error and the tries.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

#: What to install when Ray is missing.
RAY_HINT = 'pip install ".[ray]"'

#: Ray's default ports: the GCS of ``ray start --head``, and Ray Client (``ray://``).
_GCS_PORT = 6379
_CLIENT_PORT = 10001

#: Environment variables the driver hands to its workers (the package's own settings and test hooks).
_FORWARDED_PREFIX = "MITSUBA_TRILINEAR_"


class ClusterError(RuntimeError):
    """A cluster that cannot be started or reached, or Ray missing: one line naming the option."""


class TaskFailed(RuntimeError):
    """A work item failed on every try; ``label`` names it, ``tries`` counts the tries."""

    def __init__(self, label: str, tries: int, error: str) -> None:
        super().__init__(f"{label} failed after {tries} {'try' if tries == 1 else 'tries'}: {error}")
        self.label, self.tries, self.error = label, tries, error


def import_ray(option: str = "--ray"):
    """The ``ray`` module, or :class:`ClusterError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ClusterError(f"{option}: Ray is not installed; {RAY_HINT}") from None
    return ray


def parse_address(address: str, option: str = "--ray") -> tuple[str, int]:
    """``(host, port)`` of ``HOST[:PORT]`` or ``ray://HOST[:PORT]`` (default ports 6379 and 10001)."""
    text = address.strip()
    client = text.startswith("ray://")
    rest = text[len("ray://"):] if client else text
    host, sep, port = rest.rpartition(":") if ":" in rest else (rest, "", "")
    if not host or (sep and not port.isdigit()) or "/" in rest:
        raise ClusterError(f"{option} {address}: expected HOST:PORT or ray://HOST:PORT")
    number = int(port) if sep else (_CLIENT_PORT if client else _GCS_PORT)
    if not 0 < number < 65536:
        raise ClusterError(f"{option} {address}: port {number} out of range")
    return host.strip("[]"), number


def check_reachable(address: str, option: str = "--ray", timeout: float = 3.0) -> None:
    """Raise :class:`ClusterError` unless a TCP connection to ``address`` opens within ``timeout`` s."""
    host, port = parse_address(address, option)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as exc:
        reason = "timed out" if isinstance(exc, socket.timeout) else (exc.strerror or type(exc).__name__)
        raise ClusterError(f"{option} {address}: no Ray cluster reachable at {host}:{port} ({reason}); "
                           "start one with 'ray start --head'") from None


@dataclass(frozen=True)
class Cluster:
    """A started or joined cluster: its address (``None`` for a local one) and its CPUs."""

    address: str | None
    cpus: int
    #: The number of workers asked for (``None``: one per CPU).
    workers: int | None

    @property
    def worker_count(self) -> int:
        """The workers a :class:`WorkerPool` starts: those asked for, else one per CPU."""
        return self.workers or self.cpus


@contextlib.contextmanager
def cluster(address: str | None, workers: int | None = None, option: str = "--ray") -> Iterator[Cluster]:
    """Start a local Ray cluster (``address=None``; ``workers`` CPUs, default: this machine's cores)
    or join the one at ``address``; shut Ray down on leaving. ``workers`` more than the cluster's
    CPUs is an error (the extra actors would wait for ever)."""
    ray = import_ray(option)
    if address is not None and address.strip() != "auto":
        check_reachable(address, option)
    env = {k: v for k, v in os.environ.items() if k.startswith(_FORWARDED_PREFIX)}
    settings = dict(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
                    runtime_env={"env_vars": env} if env else None)
    try:
        if address is None:
            ray.init(address="local", num_cpus=workers or os.cpu_count() or 1, **settings)  # never a running one
        else:
            ray.init(address=address.strip(), **settings)
    except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ... for a cluster it cannot use
        ray.shutdown()
        where = "cannot start a local Ray cluster" if address is None else f"{address}: cannot join the Ray cluster"
        raise ClusterError(f"{option}: {where} ({' '.join(str(exc).split())[:300]})") from None
    try:
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if workers is not None and workers > cpus:
            raise ClusterError(f"--workers {workers}: the Ray cluster has only {cpus} CPUs")
        yield Cluster(address, cpus, workers)
    finally:
        ray.shutdown()


class _Worker:
    """The actor behind :class:`WorkerPool` (made a Ray actor class in :func:`_actor_class`)."""

    def __init__(self, variant: str, setup: Callable[[], Any]) -> None:
        from ..plugins import register

        register(variant)  # the driver's variant, whatever this node would choose by itself
        self.state = setup()

    def where(self) -> tuple[str, int]:
        import ray

        return ray.get_runtime_context().get_node_id(), os.cpu_count() or 1

    def set_threads(self, count: int) -> int:
        import drjit as dr

        dr.set_thread_count(count)
        return dr.thread_count()

    def run(self, task: Callable[[Any, Any], Any], item: Any) -> Any:
        return task(self.state, item)


def _actor_class(max_restarts: int):
    ray = import_ray()
    return ray.remote(num_cpus=1, max_restarts=max_restarts, max_task_retries=0)(_Worker)


def _error_text(exc: BaseException) -> str:
    """One line for a failed try: the task's own exception where Ray wraps one."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        exc = cause
    text = " ".join(str(exc).split()) or type(exc).__name__
    return f"{type(exc).__name__}: {text[:300]}"


class WorkerPool:
    """``count`` workers on the current cluster, each running ``setup()`` once (see the module).

    ``threads`` (after construction): each worker's drjit thread count, its node's
    cores divided among the workers placed there.
    """

    def __init__(self, setup: Callable[[], Any], count: int, max_restarts: int = 2) -> None:
        import mitsuba as mi

        ray = import_ray()
        actor = _actor_class(max_restarts)
        self._ray = ray
        self.actors = [actor.remote(mi.variant(), setup) for _ in range(count)]
        try:
            places = ray.get([a.where.remote() for a in self.actors])
        except Exception as exc:
            raise ClusterError(f"a worker could not start: {_error_text(exc)}") from None
        per_node: dict[str, int] = {}
        for node, _ in places:
            per_node[node] = per_node.get(node, 0) + 1
        self.threads = ray.get([a.set_threads.remote(max(1, cores // per_node[node]))
                                for a, (node, cores) in zip(self.actors, places)])

    def map(self, task: Callable[[Any, Any], Any], items: Sequence[Any], *, labels: Sequence[str] | None = None,
            retries: int = 2, ordered: bool = True,
            on_retry: Callable[[str, int, str], None] | None = None) -> Iterator[tuple[int, Any]]:
        """Yield ``(i, task(state, items[i]))`` for every item, in item order (``ordered``) or as
        they finish. ``on_retry(label, try, error)`` hears of each failed try that is tried again."""
        ray = self._ray
        labels = list(labels) if labels is not None else [f"item {i}" for i in range(len(items))]
        queue = list(range(len(items)))
        tries = [0] * len(items)
        idle = list(self.actors)
        running: dict[Any, tuple[int, Any]] = {}  # object ref -> (item, actor)
        recovering: dict[Any, Any] = {}  # ping ref -> actor whose process died
        finished: dict[int, Any] = {}
        next_out = 0
        try:
            while queue or running:
                while queue and idle:
                    i, actor = queue.pop(0), idle.pop(0)
                    tries[i] += 1
                    running[actor.run.remote(task, items[i])] = (i, actor)
                if not running and not recovering:
                    raise ClusterError("no worker is left (every worker process died)")
                ready, _ = ray.wait(list(running) + list(recovering), num_returns=1)
                ref = ready[0]
                if ref in recovering:
                    actor = recovering.pop(ref)
                    try:
                        ray.get(ref)
                        idle.append(actor)
                    except ray.exceptions.ActorDiedError:
                        pass  # out of restarts: the pool goes on without it
                    except ray.exceptions.RayActorError:
                        time.sleep(0.2)  # still restarting
                        recovering[actor.where.remote()] = actor
                    continue
                i, actor = running.pop(ref)
                try:
                    result = ray.get(ref)
                except (ray.exceptions.RayTaskError, ray.exceptions.RayActorError) as exc:
                    if isinstance(exc, ray.exceptions.RayActorError):
                        recovering[actor.where.remote()] = actor  # reuse it once Ray has restarted it
                    else:
                        idle.append(actor)
                    error = _error_text(exc)
                    if tries[i] > retries:
                        raise TaskFailed(labels[i], tries[i], error) from None
                    if on_retry is not None:
                        on_retry(labels[i], tries[i], error)
                    queue.insert(0, i)
                    continue
                idle.append(actor)
                if not ordered:
                    yield i, result
                    continue
                finished[i] = result
                while next_out in finished:
                    yield next_out, finished.pop(next_out)
                    next_out += 1
        finally:
            for ref in running:  # e.g. Ctrl-C: what is still running is not wanted
                with contextlib.suppress(Exception):
                    ray.cancel(ref)

    def close(self) -> None:
        """End the workers' processes."""
        for actor in self.actors:
            self._ray.kill(actor)
        self.actors = []

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
