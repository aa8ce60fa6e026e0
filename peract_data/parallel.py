"""Fan a function out over jobs in worker processes (the ``spawn`` start method: forking after
PyBullet, Blosc or torch have initialised can deadlock)."""
from __future__ import annotations

from typing import Any, Callable, Iterable, Iterator, Sequence


def imap_spawn(worker_fn: Callable[[Any], Any], jobs: Sequence[Any], workers: int, *, ordered: bool = True,
               initializer: Callable[[], None] | None = None,
               local_fn: Callable[[Any], Any] | None = None) -> Iterator[Any]:
    """Yield ``worker_fn(job)`` for every job: in this process (``local_fn`` if given) when
    ``workers <= 1`` or there is a single job, else in a pool of ``workers`` spawned processes
    (``worker_fn`` must be importable by name). ``ordered=False`` yields in completion order.
    The pool is terminated if the consumer stops early or an exception is raised."""
    if workers <= 1 or len(jobs) <= 1:
        fn = local_fn or worker_fn
        for job in jobs:
            yield fn(job)
        return
    import multiprocessing as mp

    pool = mp.get_context("spawn").Pool(processes=min(workers, len(jobs)), initializer=initializer)
    try:
        results: Iterable = (pool.imap if ordered else pool.imap_unordered)(worker_fn, jobs, chunksize=1)
        yield from results
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
