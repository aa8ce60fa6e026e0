"""Fan a function out over jobs: one :class:`Executor` interface, ``map(fn, jobs)`` with progress,
implemented by a pool of local worker processes (:class:`SpawnPool`) and by Ray
(``peract_data.ray_backend.RayExecutor``), so a stage runs its jobs the same way on either.

Local workers use the ``spawn`` start method: forking after PyBullet, Blosc or torch have
initialised can deadlock.
"""
from __future__ import annotations

import functools
import multiprocessing as mp
import sys
from typing import Any, Callable, Iterable, Iterator, Mapping, Protocol, Sequence

from tqdm import tqdm

from peract_data.errors import ArtifactError

__all__ = ["BACKENDS", "Executor", "SpawnPool", "check_backend", "open_executor", "imap_spawn", "progress_bar"]

BACKENDS = ("local", "ray")

Store = Callable[[Any, Any], Any]


class Executor(Protocol):
    """Where a stage's jobs run. ``with executor:`` holds its workers (or cluster connection) for
    several maps; the results do not depend on the executor."""

    workers: int

    def runs_in_this_process(self, jobs: int) -> bool:
        """Whether a map of ``jobs`` jobs runs in this process (then nothing needs to be picklable)."""

    def map(self, fn: Callable[[Any], Any], jobs: Sequence[Any], *, store: Store | None = None,
            inputs: Mapping[str, Sequence[str]] | None = None, ordered: bool = True, progress: str | None = None,
            done: int = 0) -> Iterator[Any]:
        """Yield ``fn(job)`` for every job, or ``store(job, fn(job))`` with ``store``.

        ``fn`` runs in a worker (importable by name, or a picklable object); ``store`` runs where
        the output files are: in the worker on this machine, in this process for a cluster.
        ``inputs`` names job keys holding folders the workers read, with the file names read there:
        a cluster gets those files shipped and the key pointing at its copy. ``ordered``: in job
        order, else in completion order. ``progress``: the label of a progress bar on stderr (None:
        no bar), counting ``done`` jobs finished before this map."""

    def __enter__(self) -> "Executor": ...

    def __exit__(self, exc_type, exc, tb) -> None: ...


def check_backend(backend: str) -> str:
    """``backend`` if it is ``local`` or ``ray`` (and Ray is importable); ArtifactError otherwise."""
    if backend not in BACKENDS:
        raise ArtifactError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "ray":
        try:
            import ray  # noqa: F401, PLC0415 - optional dependency, only for this backend
        except ImportError as e:
            raise ArtifactError(f"--backend ray needs the ray package ({e}); install it with "
                                "pip install 'peract[ray]' (or make install)") from None
    return backend


def open_executor(backend: str, workers: int) -> Executor:
    """The executor of ``--backend`` with ``workers`` processes (local) or Ray tasks (ray); the Ray
    connection is made when the ``with`` block is entered."""
    if check_backend(backend) == "ray":
        # ray_backend imports this module (and Ray lazily): loaded only when Ray is chosen
        from peract_data.ray_backend import RayExecutor  # noqa: PLC0415

        return RayExecutor(workers)
    return SpawnPool(workers)


def progress_bar(progress: str | None, total: int, done: int = 0) -> tqdm:
    """The progress bar of a map labelled ``progress`` (None: disabled), ``done`` of ``total`` jobs done."""
    return tqdm(total=total, initial=done, desc=progress, unit="episode", disable=progress is None,
                file=sys.stderr, dynamic_ncols=True)


def _fn_then_store(fn: Callable[[Any], Any], store: Store | None, job: Any) -> Any:
    result = fn(job)
    return result if store is None else store(job, result)


class SpawnPool:
    """The local :class:`Executor`: ``workers`` spawned processes that outlive one map, so each
    worker pays its imports and caches once (an evaluation worker also keeps its loaded
    checkpoint). The processes start on first use, as many as that map has jobs (at most
    ``workers``); a map of one job, or any map with ``workers <= 1``, runs in this process.
    Leaving the ``with`` block closes the pool, or terminates it when the block raised."""

    def __init__(self, workers: int, initializer: Callable[[], None] | None = None):
        self.workers = workers
        self.initializer = initializer
        self._pool = None

    def runs_in_this_process(self, jobs: int) -> bool:
        return self.workers <= 1 or jobs <= 1

    def map(self, fn: Callable[[Any], Any], jobs: Sequence[Any], *, store: Store | None = None,
            inputs: Mapping[str, Sequence[str]] | None = None, ordered: bool = True, progress: str | None = None,
            done: int = 0) -> Iterator[Any]:
        """:meth:`Executor.map`; ``inputs`` are read where they are (one filesystem)."""
        run = functools.partial(_fn_then_store, fn, store)
        results = map(run, jobs) if self.runs_in_this_process(len(jobs)) else self.imap(run, jobs, ordered)
        with progress_bar(progress, done + len(jobs), done) as bar:
            for result in results:
                bar.update()
                yield result

    def imap(self, worker_fn: Callable[[Any], Any], jobs: Sequence[Any], ordered: bool = True) -> Iterable:
        """``worker_fn`` over ``jobs`` in the worker processes (started here on first use)."""
        if self._pool is None:
            size = max(1, min(self.workers, len(jobs)))
            self._pool = mp.get_context("spawn").Pool(processes=size, initializer=self.initializer)
        return (self._pool.imap if ordered else self._pool.imap_unordered)(worker_fn, jobs, chunksize=1)

    def close(self) -> None:
        self._stop(self._pool.close if self._pool is not None else None)

    def terminate(self) -> None:
        self._stop(self._pool.terminate if self._pool is not None else None)

    def _stop(self, how: Callable[[], None] | None) -> None:
        if how is not None:
            how()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> "SpawnPool":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close() if exc_type is None else self.terminate()


def imap_spawn(worker_fn: Callable[[Any], Any], jobs: Sequence[Any], workers: int, *, ordered: bool = True,
               initializer: Callable[[], None] | None = None,
               local_fn: Callable[[Any], Any] | None = None, pool: SpawnPool | None = None) -> Iterator[Any]:
    """Yield ``worker_fn(job)`` for every job: in this process (``local_fn`` if given) when
    ``workers <= 1`` or there is a single job, else in ``pool`` when given (its own worker count
    and initializer apply) or in a pool of ``workers`` spawned processes made for this call
    (``worker_fn`` must be importable by name). ``ordered=False`` yields in completion order.
    A pool made here is terminated if the consumer stops early or an exception is raised."""
    if workers <= 1 or len(jobs) <= 1:
        yield from map(local_fn or worker_fn, jobs)
        return
    if pool is not None:
        yield from pool.imap(worker_fn, jobs, ordered)
        return
    with SpawnPool(workers, initializer) as own:
        yield from own.imap(worker_fn, jobs, ordered)
