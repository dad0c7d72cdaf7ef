"""Ray for the pipeline's steps: a cluster handle and one entry point that maps a step's work
over actors and yields the results in order (docs/scaling.md).

A step opens `connect(ray_address)` BEFORE it touches its output file (an unreachable cluster
fails fast, naming the address), then hands `Cluster.map` a factory (picklable, called once per
actor to build its extractor or matcher), its tasks (a payload plus the keys of the shared inputs
it needs, e.g. the images of a chunk of pairs) and `load(key)`, run on the driver. It writes the
results, which come back in task order, with the writer it already uses: the driver alone
writes, so the files are those of one process. `ray_address=None` runs the work in this process:
one worker, or `workers` threads each with its own worker and its share of the cores (on CPU,
one item per core on one thread each beats one item on all cores: docs/throughput.md).

On Ray each shared input is read once on the driver, `ray.put` once into the object store
(no shared filesystem is assumed) and released after the last task that needs it. An actor
whose process dies is restarted by Ray, which reruns its constructor and retries its pending
tasks (`max_restarts`, `max_task_retries`): a killed worker costs its chunk, not the run.
Nothing below the steps (matchers, models, io) knows of Ray.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import queue
import socket
from collections.abc import Callable, Hashable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

LOCAL = "local"
"""`ray_address` that starts a Ray cluster on this machine for the call, shut down after it."""
CONNECT_TIMEOUT_S = 5.0  # an address that does not answer within this is reported unreachable
MAX_RESTARTS = 3  # per actor: a process killed more often than this fails the call
IN_FLIGHT = 2  # tasks queued per actor: the next chunk's inputs travel while one runs


class ClusterUnreachable(ConnectionError):
    """No Ray cluster answers at the given address."""


@dataclass(frozen=True)
class Task:
    """One unit of work: `payload` goes to the worker as is, with the shared inputs of `needs`
    (keys for `load`) as a dict; `size` counts it on the progress bar (e.g. its pairs)."""

    payload: Any
    needs: tuple[Hashable, ...] = ()
    size: int = 1


def _import_ray():
    try:
        import ray
    except ImportError as e:
        raise ImportError(
            'Ray is not installed: pip install -e ".[ray]" (or give ray_address=None)'
        ) from e
    return ray


def _check_reachable(address: str) -> None:
    """Fail in seconds, naming `address`, where ray.init would retry for a minute."""
    if address == "auto":
        return  # ray.init finds the local cluster itself and says so when there is none
    host, _, port = address.removeprefix("ray://").rpartition(":")
    host = host.strip("[]")  # an IPv6 address
    if not host or not port.isdigit():
        raise ValueError(
            f"Ray address {address!r} is not 'local', 'auto', 'host:port' or 'ray://host:port'"
        )
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise ClusterUnreachable(
            f"No Ray cluster answers at {address!r} ({e}); start one with `ray start --head` "
            "or check the address"
        ) from None


def _runtime_env() -> dict:
    """Ship this very package to the workers, so that they run the driver's code (a plain
    checkout, another machine, or an install of another version on the cluster)."""
    return {"py_modules": [str(Path(__file__).resolve().parent)]}


class Cluster:
    """A Ray connection held by `connect` (or none: `address` None runs everything here)."""

    def __init__(self, address: str | None):
        self.address = address

    def map(
        self,
        factory: Callable[[], Callable[[Any, dict], Any]],
        tasks: Sequence[Task],
        load: Callable[[Hashable], Any],
        *,
        workers: int | None = None,
        threads_per_worker: int | None = None,
        prefetch: Callable[[Callable, list], Iterable[tuple[Task, dict]]] | None = None,
        desc: str = "work",
        unit: str = "item",
    ) -> Iterator[Any]:
        """`work(task.payload, {key: load(key) for key in task.needs})` for each task, in task
        order, where `work = factory()` is built once per worker.

        On Ray, `workers` actors (default: one per GPU of the cluster, else one per CPU) each
        take a GPU when the cluster has one, else `threads_per_worker` CPU threads (default:
        the cluster's CPUs shared out). Without Ray, `workers` threads here (default: one per
        core, one in all with a GPU), each with `threads_per_worker` torch and OpenCV threads
        (default: the cores shared out); `prefetch(gather, tasks)`, if given, loads a task's
        inputs ahead of its work.
        """
        from tqdm import tqdm

        if workers is not None and workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        if self.address is None:
            results = _run_here(factory, tasks, load, prefetch, workers, threads_per_worker)
        else:
            results = _run_on_ray(factory, tasks, load, workers, threads_per_worker)
        with tqdm(total=sum(t.size for t in tasks), desc=desc, unit=unit) as bar:
            for task, result in zip(tasks, results, strict=True):
                yield result
                bar.update(task.size)


@contextlib.contextmanager
def connect(
    address: str | None, *, workers: int | None = None, threads_per_worker: int | None = None
) -> Iterator[Cluster]:
    """Connect to the Ray cluster at `address` for the block: `None` = no Ray, `"local"` = a
    cluster started here and shut down after (this machine's CPUs, or `workers` x
    `threads_per_worker` if more), `"auto"`, `"host:6379"` or `"ray://host:10001"` = a
    running cluster. A connection this process already holds (the pipeline's) is used as it
    is and left open."""
    if address is None:
        yield Cluster(None)
        return
    ray = _import_ray()
    if ray.is_initialized():
        yield Cluster(address)
        return
    if address != LOCAL:
        _check_reachable(address)
    try:
        if address == LOCAL:
            ray.init(
                num_cpus=max(os.cpu_count() or 1, (workers or 1) * (threads_per_worker or 1)),
                include_dashboard=False,
                runtime_env=_runtime_env(),
                logging_level=logging.WARNING,
            )
        else:
            ray.init(address=address, runtime_env=_runtime_env(), logging_level=logging.WARNING)
    except ConnectionError as e:
        raise ClusterUnreachable(f"Cannot connect to the Ray cluster at {address!r}: {e}") from e
    logger.info("Ray cluster %s: %s", address, _describe_resources(ray.cluster_resources()))
    try:
        yield Cluster(address)
    finally:
        ray.shutdown()


def _describe_resources(resources: dict) -> str:
    nodes = sum(1 for key in resources if key.startswith("node:") and "internal" not in key)
    return f"{nodes} node(s), {resources.get('CPU', 0):g} CPUs, {resources.get('GPU', 0):g} GPUs"


def cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _run_here(factory, tasks, load, prefetch, workers, threads) -> Iterator[Any]:
    """The tasks in this process, on one worker or on `workers` threads with a worker each.

    Why threads: at 2,048 keypoints one MambaGlue pair on both cores of a 2-core machine is
    only 1.4x as fast as on one core (the fused attention kernel scales poorly), while two
    pairs side by side, one core each, keep both busy; torch and OpenCV release the GIL
    in their kernels. Each thread has its own worker (as a Ray actor does), unless the worker
    says it is `thread_safe`: then the threads share it (a matcher and its cache of encoded
    images). By default (`workers=None`) one thread per core, or one in all with a GPU or for
    a worker that says `side_by_side = False` (its own kernels already use the cores: one task
    at a time holds less in memory). Results come back in task order.
    """
    import torch

    first = factory()
    if workers is None:
        alone = torch.cuda.is_available() or not getattr(first, "side_by_side", True)
        workers = 1 if alone else cores()

    def gather(task: Task) -> dict:
        return {key: load(key) for key in task.needs}

    items = prefetch(gather, list(tasks)) if prefetch else ((t, gather(t)) for t in tasks)
    if workers == 1:
        with _threads(threads) if threads else contextlib.nullcontext():
            for task, shared in items:
                yield first(task.payload, shared)
        return
    with _threads(threads or max(1, cores() // workers)):
        idle: queue.SimpleQueue = queue.SimpleQueue()
        shared_work = getattr(first, "thread_safe", False)
        for i in range(workers):
            idle.put(first if shared_work or i == 0 else factory())

        def run(task: Task, shared: dict) -> Any:
            work = idle.get()
            try:
                return work(task.payload, shared)
            finally:
                idle.put(work)

        pool = ThreadPoolExecutor(workers, thread_name_prefix="worker")
        pending: collections.deque = collections.deque()
        try:
            for task, shared in items:
                pending.append(pool.submit(run, task, shared))
                if len(pending) > IN_FLIGHT * workers:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


@contextlib.contextmanager
def _threads(threads: int) -> Iterator[None]:
    """torch and OpenCV on `threads` threads for the block (process-wide), then as before."""
    import cv2
    import torch

    before = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])


def _limit_threads(threads: int) -> None:
    """Make torch and OpenCV use `threads` threads in this process (an actor's share)."""
    import cv2
    import torch

    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


class _Worker:
    """The Ray actor: builds the step's worker once, then runs tasks on it."""

    def __init__(self, factory: Callable, threads: int):
        _limit_threads(threads)
        self.threads = threads
        self.work = factory()

    def describe(self) -> str:
        import ray

        gpus = ray.get_gpu_ids()
        device = f"GPU {','.join(map(str, gpus))}" if gpus else f"CPU x{self.threads} threads"
        return f"{socket.gethostname()} pid {os.getpid()}: {device}"

    def run(self, payload: Any, refs: dict) -> Any:
        import ray

        keys = list(refs)
        values = ray.get([refs[key] for key in keys])
        return self.work(payload, dict(zip(keys, values, strict=True)))


def _run_on_ray(factory, tasks, load, workers, threads_per_worker) -> Iterator[Any]:
    ray = _import_ray()
    resources = ray.cluster_resources()
    cpus, gpus = resources.get("CPU", 0), resources.get("GPU", 0)
    workers = workers or max(1, int(gpus) or int(cpus))
    threads = threads_per_worker or max(1, int(cpus // workers))
    if threads * workers > cpus:
        raise ValueError(
            f"{workers} workers x {threads} threads need {threads * workers} CPUs; the Ray "
            f"cluster has {cpus:g}: give fewer workers or threads_per_worker"
        )
    options: dict[str, Any] = {
        "num_cpus": threads,
        "max_restarts": MAX_RESTARTS,
        "max_task_retries": MAX_RESTARTS,
    }
    if gpus:
        options["num_gpus"] = min(1.0, gpus / workers)
    actor_class = ray.remote(_Worker).options(**options)
    actors = [actor_class.remote(factory, threads) for _ in range(workers)]
    try:
        described = ray.get([actor.describe.remote() for actor in actors])
        logger.info("Ray: %d workers: %s", workers, "; ".join(described))
        yield from _schedule(ray, actors, list(tasks), load)
    finally:
        for actor in actors:
            ray.kill(actor, no_restart=True)


def _schedule(ray, actors: list, tasks: list[Task], load: Callable) -> Iterator[Any]:
    """Keep `IN_FLIGHT` tasks queued on each actor (the least loaded first), no more than that
    many ahead of the next result due, and yield the results in task order."""
    last_use = {key: i for i, task in enumerate(tasks) for key in task.needs}
    refs: dict[Hashable, Any] = {}  # shared inputs in the object store, until their last task
    load_of = [0] * len(actors)
    in_flight: dict[Any, tuple[int, int]] = {}  # result ref -> (task index, actor index)
    done: dict[int, Any] = {}
    window = IN_FLIGHT * len(actors)
    submitted = 0
    for due in range(len(tasks)):
        while due not in done:
            while submitted < len(tasks) and submitted < due + window and min(load_of) < IN_FLIGHT:
                task, actor = tasks[submitted], load_of.index(min(load_of))
                for key in task.needs:
                    if key not in refs:
                        refs[key] = ray.put(load(key))
                ref = actors[actor].run.remote(task.payload, {k: refs[k] for k in task.needs})
                for key in task.needs:
                    if last_use[key] == submitted:
                        del refs[key]  # the queued task holds it from here on
                in_flight[ref] = (submitted, actor)
                load_of[actor] += 1
                submitted += 1
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            index, actor = in_flight.pop(ready[0])
            load_of[actor] -= 1
            done[index] = ray.get(ready[0])
        yield done.pop(due)
