"""Executors: where the per-item work of a batch stage (a pair for match, a query for localize) runs.

A stage gives a picklable *worker factory* (builds a worker that loads its model or opens its
stores once, then maps an item to a value) and a list of items; the executor yields one
``Outcome`` per item in completion order. The caller, in the driver process, is the single writer
of the output store, so the store stays crash-safe whatever the executor.

- ``local``: in this process, one item after the other.
- ``ray``: Ray actors, one per worker, each built once; a worker that dies (kill -9, out of memory)
  is restarted by Ray and its items are retried on any worker. An item whose attempts all fail
  (worker deaths or unexpected errors) comes back as failed with the last reason. Bad input (a
  ``DatasetError``) is never retried: it would fail the same way.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import socket
import time
import traceback
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Hashable, Iterable, Iterator

from .errors import DatasetError, StoreWriteError, UsageError
from .options import setting

logger = logging.getLogger(__name__)

EXECUTORS = ("local", "ray")
DEFAULT_MAX_ATTEMPTS = 3
TASKS_IN_FLIGHT_PER_WORKER = 2  # one running, one queued, so a worker never waits for the driver
PING_INTERVAL_S = 0.5  # how often a failed worker is asked whether Ray has restarted it
WORKER_GONE_AFTER_S = 300.0  # with every worker failing this long, the batch stops
STOP_TIMEOUT_S = 30.0  # for the workers to close their stores at the end of a batch
INLINE_FACTORY_BYTES = 50_000  # below Ray's limit for arguments it carries inside a task (100 KiB)
ADDRESS_TIMEOUT_S = 5.0  # an --address where nothing answers this long is refused, not waited on for ever


@dataclass
class Outcome:
    item: Hashable
    value: Any = None
    error: str | None = None  # why the item failed; None when it succeeded
    attempts: int = 1
    store_full: bool = False  # the worker could not write its own store (sharded match): stop the batch
    bad_input: bool = False  # failed on a DatasetError: a rerun fails the same way until the input is fixed

    @property
    def ok(self) -> bool:
        return self.error is None


def _unexpected(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


@dataclass(frozen=True)
class ExecutorOptions:
    kind: str = setting("local", "local: this process; ray: Ray workers (pip install 'neurhal-loc[distributed]').",
                        flag="--executor", choices=EXECUTORS)
    workers: int = setting(2, "Ray workers (each loads the model once); a local Ray runtime gets this many CPUs.", low=1)
    address: str | None = setting(None, "Ray: an existing cluster ('auto' or HOST:PORT) instead of a local one.")
    max_attempts: int = setting(DEFAULT_MAX_ATTEMPTS, "Attempts per item when a worker dies or errors unexpectedly "
                                "(bad input is not retried).", low=1)

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise ValueError(f"unknown executor {self.kind!r}; known: {', '.join(EXECUTORS)}")
        if self.workers < 1 or self.max_attempts < 1:
            raise ValueError("workers and max_attempts must be at least 1")
        if self.address and self.kind != "ray":
            raise ValueError("--address needs --executor ray")


def execute(factory: Callable[[], Callable[[Any], Any]], items: Iterable[Hashable],
            options: ExecutorOptions | None = None) -> Iterator[Outcome]:
    """One Outcome per item, in completion order."""
    options = options or ExecutorOptions()
    items = list(items)
    if not items:
        return iter(())
    if options.kind == "ray":
        return _run_ray(factory, items, options)
    return _run_local(factory, items, options.max_attempts)


def _call(worker: Callable[[Any], Any], item: Hashable) -> tuple[str, Any]:
    """('ok', value) | ('bad', reason) for bad input | ('store', reason) when the worker's own store
    cannot be written | ('usage', reason) when the command cannot run as asked (the batch stops, in this
    process and on Ray alike) | ('error', reason) for anything else."""
    try:
        return "ok", worker(item)
    except UsageError as err:  # the command cannot run as asked: no item would succeed, stop the batch
        return "usage", str(err)
    except StoreWriteError as err:
        return "store", str(err)
    except DatasetError as err:
        return "bad", str(err)
    except Exception as exc:  # a bug or a transient fault: worth another attempt, then recorded
        logger.debug("item %s failed:\n%s", item, traceback.format_exc())
        return "error", _unexpected(exc)


def _run_local(factory, items: list, max_attempts: int) -> Iterator[Outcome]:
    worker = factory()
    for item in items:
        for attempt in range(1, max_attempts + 1):
            status, value = _call(worker, item)
            if status == "usage":
                raise UsageError(value)
            if status != "error":
                break
            logger.warning("item %s failed (attempt %d of %d): %s", item, attempt, max_attempts, value)
        yield _outcome(item, status, value, attempt)


def _outcome(item, status: str, value, attempt: int) -> Outcome:
    if status == "ok":
        return Outcome(item, value, attempts=attempt)
    return Outcome(item, error=value, attempts=attempt, store_full=status == "store", bad_input=status == "bad")


# ---------------------------------------------------------------------------------------------
# Ray


class _WorkerActor:
    """The body of a Ray actor: builds the worker once, then runs items."""

    def __init__(self, factory):
        self.worker = factory()

    def run(self, item):
        return _call(self.worker, item)

    def pid(self) -> int:
        return os.getpid()

    def close(self) -> None:
        close = getattr(self.worker, "close", None)
        if close is not None:
            close()


@contextlib.contextmanager
def executor_session(options: ExecutorOptions | None) -> Iterator[None]:
    """Start the executor's runtime (Ray) before a stage opens its output store and stop it after: a runtime
    that cannot start (nothing at --address, a HOME Ray cannot write) is then one usage line with nothing
    created, not a traceback after the store was made."""
    started = options is not None and options.kind == "ray" and start_ray(options)
    try:
        yield
    finally:
        if started:
            import ray

            ray.shutdown()


def start_ray(options: ExecutorOptions) -> bool:
    """Connect to ``options.address`` or start a local runtime with ``options.workers`` CPUs (at most this
    machine's); True if this call started it (and so must stop it)."""
    try:
        import ray
    except ImportError:
        raise UsageError("--executor ray needs Ray: pip install 'neurhal-loc[distributed]'") from None
    if options.address:
        _check_address(options.address)
    if ray.is_initialized():
        return False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no network calls from a localization batch
    # Ray announces on every start that its (secure) default token authentication is on: noise here
    logging.getLogger("ray._private.authentication.authentication_token_setup").setLevel(logging.ERROR)
    try:
        if options.address:
            ray.init(address=options.address, logging_level=logging.WARNING, log_to_driver=False)
        else:
            ray.init(num_cpus=local_worker_count(options), include_dashboard=False,
                     logging_level=logging.WARNING, log_to_driver=False)
    except (OSError, ConnectionError, RuntimeError, ValueError) as exc:  # its files, no cluster at 'auto', a bad address
        raise UsageError(f"Ray could not start ({_unexpected(exc)})") from None
    return True


def _check_address(address: str) -> None:
    """A HOST:PORT where nothing listens is a usage error now; Ray itself would retry it for ever. 'auto', a Ray
    Client address (ray://...) and other forms are Ray's to resolve."""
    host, _, port = address.rpartition(":")
    host = host.strip("[]")  # an IPv6 address: [::1]:6379
    if address == "auto" or "://" in address or not host or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=ADDRESS_TIMEOUT_S).close()
    except OSError as exc:
        raise UsageError(f"--address {address}: no Ray cluster answers there ({exc.strerror or exc})") from None


def local_worker_count(options: ExecutorOptions, items: int | None = None) -> int:
    """Workers that run on this machine at once: 1 in this process, Ray's on a local runtime (at most its CPUs and
    the items), 0 on a cluster given by --address (its memory and CPUs are not this machine's)."""
    if options.kind != "ray":
        return 1
    if options.address:
        return 0
    return worker_count(options, items if items is not None else options.workers, os.cpu_count() or 1, quiet=True)


def worker_count(options: ExecutorOptions, items: int, cpus: int, quiet: bool = False) -> int:
    """Ray workers to start: --workers, but no more than the items (a worker loads a model for nothing) nor
    the CPUs the runtime has (the others would never be scheduled, each holding its memory)."""
    count = max(1, min(options.workers, items, cpus))
    if count < options.workers and not quiet:
        log = logger.warning if cpus < min(options.workers, items) else logger.info  # fewer items is no surprise
        log("starting %d Ray worker(s), not %d: %d item(s), %d CPU(s)", count, options.workers, items, cpus)
    return count


def _run_ray(factory, items: list, options: ExecutorOptions) -> Iterator[Outcome]:
    import ray
    from ray.exceptions import RayActorError, RayError

    started_here = start_ray(options)
    actors = []
    try:
        # max_restarts=-1: Ray brings a dead worker back (rebuilding it from the factory); its lost
        # calls fail with RayActorError and the driver resubmits them.
        actor_class = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=0)(_WorkerActor)
        count = worker_count(options, len(items), int(ray.cluster_resources().get("CPU", 1)))
        actors = [actor_class.remote(_constructor_argument(factory, ray)) for _ in range(count)]
        yield from _schedule(actors, items, options.max_attempts, ray, RayActorError, RayError)
    finally:
        _stop_workers(actors, ray, RayError)
        if started_here:
            ray.shutdown()


def _stop_workers(actors: list, ray, RayError) -> None:
    """Let each worker close what it holds open (a shard writer its store and lock), then end it, so
    that on a long-lived cluster nothing of this batch stays behind."""
    try:
        ray.get([actor.close.remote() for actor in actors], timeout=STOP_TIMEOUT_S)
    except RayError as exc:  # a dead or stuck worker: its stores are crash-safe anyway
        logger.warning("a Ray worker did not close cleanly: %s", _unexpected(exc))
    for actor in actors:
        ray.kill(actor)


def _constructor_argument(factory, ray):
    """The factory itself when it is small: Ray then carries it inside each actor's creation task,
    which a restart can always replay. A large one (a dataset of many frames) goes into the object
    store once, referenced from every actor; Ray warns that a restart needs that object, which the
    driver holds for the whole batch."""
    try:
        small = len(pickle.dumps(factory)) < INLINE_FACTORY_BYTES
    except Exception:  # not plain-picklable: let Ray's own serializer handle it
        small = False
    return factory if small else ray.put(factory)


def _schedule(actors, items, max_attempts, ray, RayActorError, RayError) -> Iterator[Outcome]:
    """Keep every healthy worker busy; a worker whose call failed is pinged until Ray has it back,
    so its retries go to the others instead of burning their attempts on a restarting worker. A
    retried item runs alone on its worker: if it is the one that kills workers, it takes no
    innocent item down with it."""
    n = len(actors)
    queue = deque((item, 1) for item in items)
    retries: deque = deque()
    load = [0] * n
    alone = [False] * n  # running a retried item
    healthy = [True] * n
    unhealthy_since = [0.0] * n
    running: dict = {}  # ObjectRef -> (item, attempt, worker index)
    pings: dict = {}  # ObjectRef -> worker index
    next_ping: dict[int, float] = {}  # worker index -> when to ping it again
    last_error = ""

    def send(idx: int, item, attempt: int) -> None:
        running[actors[idx].run.remote(item)] = (item, attempt, idx)
        load[idx] += 1
        alone[idx] = attempt > 1

    def submit() -> None:
        while retries:
            idle = [i for i in range(n) if healthy[i] and load[i] == 0]
            if not idle:
                break
            send(idle[0], *retries.popleft())
        while queue:
            free = [i for i in range(n) if healthy[i] and not alone[i] and load[i] < TASKS_IN_FLIGHT_PER_WORKER]
            if not free:
                return
            send(min(free, key=load.__getitem__), *queue.popleft())

    def suspect(idx: int) -> None:
        if healthy[idx]:
            healthy[idx] = False
            unhealthy_since[idx] = time.monotonic()
            next_ping[idx] = time.monotonic()

    submit()
    while running or queue or retries:
        now = time.monotonic()
        for idx, when in list(next_ping.items()):
            if when <= now:
                del next_ping[idx]
                pings[actors[idx].pid.remote()] = idx
        if (queue or retries) and not running and all(not h and now - t > WORKER_GONE_AFTER_S for h, t in zip(healthy, unhealthy_since)):
            raise UsageError(f"every Ray worker failed for {WORKER_GONE_AFTER_S:.0f} s; last error: {last_error}")
        ready, _ = ray.wait(list(running) + list(pings), num_returns=1, timeout=0.25)
        if not ready:
            continue
        ref = ready[0]
        if ref in pings:
            idx = pings.pop(ref)
            try:
                ray.get(ref)
                healthy[idx] = True
                logger.info("Ray worker %d is back", idx)
            except RayError as exc:
                last_error = _unexpected(exc)
                next_ping[idx] = time.monotonic() + PING_INTERVAL_S
            submit()
            continue
        item, attempt, idx = running.pop(ref)
        load[idx] -= 1
        alone[idx] = False
        try:
            status, value = ray.get(ref)
        except RayActorError as exc:
            status, value = "error", f"worker died ({type(exc).__name__})"
            last_error = _unexpected(exc)
            suspect(idx)
        except RayError as exc:
            status, value = "error", _unexpected(exc)
        if status == "usage":
            raise UsageError(value)
        if status == "error" and attempt < max_attempts:
            logger.warning("item %s: %s; retrying (attempt %d of %d)", item, value, attempt + 1, max_attempts)
            retries.append((item, attempt + 1))
        else:
            yield _outcome(item, status, value, attempt)
        submit()
