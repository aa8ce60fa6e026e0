"""imap_spawn and SpawnPool: results in order, a pool reused across maps, cleanup on errors."""
import os

import pytest

from peract_data.parallel import SpawnPool, imap_spawn

pytestmark = pytest.mark.slow  # every test here starts spawn worker processes


def worker_pid(job):
    if job == "fail":
        raise RuntimeError("this job fails")
    return job, os.getpid()


def test_imap_spawn_runs_in_order_in_other_processes():
    out = list(imap_spawn(worker_pid, list(range(6)), 2))
    assert [job for job, _ in out] == list(range(6))
    assert os.getpid() not in {pid for _, pid in out}
    local = list(imap_spawn(worker_pid, [1, 2], 1))
    assert {pid for _, pid in local} == {os.getpid()}


def test_spawn_pool_keeps_its_workers_across_maps():
    with SpawnPool(2) as pool:
        assert pool._pool is None                             # nothing started before first use
        first = {pid for _, pid in imap_spawn(worker_pid, list(range(8)), 2, pool=pool)}
        second = {pid for _, pid in imap_spawn(worker_pid, list(range(8)), 2, pool=pool)}
        assert len(first | second) <= 2 and os.getpid() not in first  # no new processes for the second map
    assert pool._pool is None


def test_spawn_pool_is_terminated_when_a_job_fails():
    with pytest.raises(RuntimeError, match="this job fails"):
        with SpawnPool(2) as pool:
            list(imap_spawn(worker_pid, [1, "fail", 3], 2, pool=pool))
    assert pool._pool is None


def with_store_pid(job, result):
    return (*result, os.getpid())


def test_spawn_pool_map_stores_in_the_worker_and_runs_one_job_here():
    with SpawnPool(2) as pool:
        out = list(pool.map(worker_pid, list(range(4)), store=with_store_pid))
        assert [job for job, _, _ in out] == list(range(4))                       # job order
        assert all(pid == store_pid != os.getpid() for _, pid, store_pid in out)  # stored where it ran
        unordered = list(pool.map(worker_pid, list(range(4)), ordered=False))
        assert sorted(job for job, _ in unordered) == list(range(4))
        assert pool.runs_in_this_process(1) and not pool.runs_in_this_process(2)
        assert list(pool.map(worker_pid, [7], store=with_store_pid)) == [(7, os.getpid(), os.getpid())]
