"""Scale-out on Ray (``--backend ray`` of ``peract generate`` and ``peract eval``): the Ray
:class:`peract_data.parallel.Executor`.

A map splits its jobs into ``workers`` shards (job i into shard ``i % workers``) and runs each shard
as one Ray task on the cluster that ``RAY_ADDRESS`` names (without it, an already initialised Ray
in this process, else a local Ray instance started here and shut down at the end). A shard's task
is a generator: it yields one result per job, which travels back through Ray's object store, so
the cluster's nodes need peract installed (the same version: checked) but no shared filesystem:
the files the jobs read are shipped to them, and the driver writes every output file (the map's
``store``), exactly as the local backend does.

Ray is an optional dependency (``pip install 'peract[ray]'``); nothing here imports it until a
stage asks for the Ray backend.
"""
from __future__ import annotations

import contextlib
import functools
import os
import re
import socket
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

from peract_data.errors import ArtifactError
from peract_data.parallel import Store, progress_bar
from peract_data.storage import code_version

__all__ = ["RayExecutor", "ray_session", "imap_shards", "shard_jobs"]


PROBE_TIMEOUT_S = 5.0
"""Seconds a ``RAY_ADDRESS`` gets to accept a connection and answer as a Ray (gRPC) server."""
LOCAL_START_TRIES = 2
"""Tries at starting a local Ray: on a loaded machine its processes may miss Ray's 30 s limit once."""
_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])  # + empty SETTINGS
_HTTP2_SETTINGS = 4


@contextlib.contextmanager
def ray_session() -> Iterator[None]:
    """Connect to Ray for the duration of the block: reuse a Ray already initialised in this
    process, else ``ray.init(address=$RAY_ADDRESS)`` (a new local instance when unset), which is
    shut down again when the block ends."""
    import ray  # noqa: PLC0415 - optional dependency, only for this backend

    if ray.is_initialized():
        yield
        return
    address = os.environ.get("RAY_ADDRESS") or None
    _probe(address)
    _init(ray, address)
    try:
        yield
    finally:
        ray.shutdown()


def _init(ray, address: str | None) -> None:
    """``ray.init``, with its failures as one line naming the cause and the remedy; a local start
    that times out is tried :data:`LOCAL_START_TRIES` times."""
    where = f"RAY_ADDRESS={address}" if address else "a local Ray instance"
    for attempt in range(1, LOCAL_START_TRIES + 1):
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
            return
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise ArtifactError(f"cannot start or reach {where}: {_first_line(e)}; "
                                "check RAY_ADDRESS (ray status) or use --backend local") from None
        except Exception as e:  # Ray's own startup timeout is a bare Exception
            with contextlib.suppress(Exception):
                ray.shutdown()  # the processes of the failed start
            if address is not None or attempt == LOCAL_START_TRIES:
                raise ArtifactError(
                    f"{where} did not start ({_first_line(e)}, {attempt} tries): its processes missed Ray's start-up "
                    "limit, usually on a busy machine; retry when the machine is less loaded, start Ray yourself "
                    "(ray start --head, then RAY_ADDRESS=127.0.0.1:6379) or use --backend local") from None


def _first_line(e: BaseException) -> str:
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


def _probe(address: str | None, timeout: float = PROBE_TIMEOUT_S) -> None:
    """Fail fast on a ``host:port`` where no Ray listens: nobody (``ray.init`` would retry for
    minutes), or a server that does not answer the HTTP/2 greeting as Ray's gRPC server does
    (``ray.init`` would wait on it for minutes)."""
    m = re.fullmatch(r"([\w.-]+):(\d+)", address or "")
    if not m:
        return  # unset, "auto", "ray://...": left to Ray
    try:
        conn = socket.create_connection((m.group(1), int(m.group(2))), timeout=timeout)
    except OSError as e:
        raise ArtifactError(f"no Ray cluster answers at RAY_ADDRESS={address} ({e.strerror or e}); "
                            "start one (ray start --head) or fix RAY_ADDRESS") from None
    with conn:
        try:
            conn.sendall(_HTTP2_PREFACE)
            reply = _read_frame_header(conn)
            why = "it closed the connection" if reply is None else "it answered, but not as Ray's gRPC server does"
        except socket.timeout:
            reply, why = None, f"no reply within {timeout:g} s"
        except OSError as e:
            reply, why = None, e.strerror or str(e)
    if reply is None or reply[3] != _HTTP2_SETTINGS:
        raise ArtifactError(f"RAY_ADDRESS={address} is not a Ray cluster ({why}: something else listens on that "
                            "port); point RAY_ADDRESS at the head's GCS address (ray status) or use --backend local")


def _read_frame_header(conn: socket.socket) -> bytes | None:
    """The 9-byte header of the first HTTP/2 frame ``conn`` sends, or None when it closes first."""
    data = b""
    while len(data) < 9:
        chunk = conn.recv(9 - len(data))
        if not chunk:
            return None
        data += chunk
    return data


class RayExecutor:
    """The Ray :class:`peract_data.parallel.Executor`: ``workers`` Ray tasks a map. ``with`` it, one
    Ray connection serves every map; a map outside the block connects for itself."""

    def __init__(self, workers: int):
        self.workers = workers
        self._session = contextlib.ExitStack()

    def runs_in_this_process(self, jobs: int) -> bool:
        return False

    def map(self, fn: Callable[[Any], Any], jobs: Sequence[Any], *, store: Store | None = None,
            inputs: Mapping[str, Sequence[str]] | None = None, ordered: bool = True, progress: str | None = None,
            done: int = 0) -> Iterator[Any]:
        """:meth:`peract_data.parallel.Executor.map` on the cluster; ``store`` runs here."""
        files = _read_inputs(jobs, inputs or {})
        waiting: dict[int, Any] = {}   # ordered: results that arrived before an earlier job's
        next_i = 0
        with ray_session(), progress_bar(progress, done + len(jobs), done) as bar:
            for i, result in imap_shards(functools.partial(_map_shard, fn), shard_jobs(jobs, self.workers),
                                         blobs=[files]):
                waiting[i] = result if store is None else store(jobs[i], result)
                bar.update()
                while waiting and (not ordered or next_i in waiting):
                    yield waiting.pop(next_i if ordered else i)
                    next_i += 1

    def __enter__(self) -> "RayExecutor":
        self._session.enter_context(ray_session())
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self._session.close()


def shard_jobs(jobs: Sequence[Any], shards: int) -> list[list[tuple[int, Any]]]:
    """``(i, job)`` pairs split into at most ``shards`` lists, job i into list ``i % shards``, keeping
    their order; empty lists are dropped."""
    n = max(1, int(shards))
    out = [[(i, job) for i, job in enumerate(jobs) if i % n == k] for k in range(n)]
    return [s for s in out if s]


def _read_inputs(jobs: Sequence[dict], inputs: Mapping[str, Sequence[str]]) -> dict[str, dict[str, dict[str, bytes]]]:
    """{job key: {folder: {file name: bytes}}} of every folder the jobs name under the keys of ``inputs``."""
    return {key: {folder: {name: (Path(folder) / name).read_bytes() for name in names}
                  for folder in dict.fromkeys(str(job[key]) for job in jobs)}
            for key, names in inputs.items()}


def _map_shard(fn: Callable[[Any], Any], shard: list[tuple[int, dict]],
               files: dict[str, dict[str, dict[str, bytes]]]) -> Iterator[tuple[int, Any]]:
    """The body of one shard's Ray task: write the shipped input folders to a temporary folder
    (removed at the end), then ``(i, fn(job))`` for every job, its input keys pointing at the copies."""
    with tempfile.TemporaryDirectory(prefix="peract-inputs-") as tmp:
        copies: dict[str, dict[str, str]] = {}
        for key, folders in files.items():
            for n, (folder, content) in enumerate(folders.items()):
                copy = Path(tmp) / key / str(n) / Path(folder).name
                copy.mkdir(parents=True)
                for name, data in content.items():
                    (copy / name).write_bytes(data)
                copies.setdefault(key, {})[folder] = str(copy)
        for i, job in shard:
            yield i, fn({**job, **{key: where[str(job[key])] for key, where in copies.items()}})


def _run_shard(fn: Callable[..., Iterable[Any]], payload: Any, *blobs: Any) -> Iterator[Any]:
    """The Ray task of one shard: first this worker's peract version, then ``fn``'s items."""
    yield {"peract_version": code_version()}
    yield from fn(payload, *blobs)


def _unwrap(e: BaseException) -> BaseException:
    """A Ray task's exception as the driver should see it: the task's own ArtifactError (a
    one-line message for the CLI), else Ray's error."""
    cause = getattr(e, "cause", None)
    if isinstance(cause, ArtifactError):
        return ArtifactError(str(cause).splitlines()[0])
    return e


def imap_shards(fn: Callable[..., Iterable[Any]], payloads: Sequence[Any], *, blobs: Sequence[Any] = (),
                num_cpus: float = 1) -> Iterator[Any]:
    """Run ``fn(payload, *blobs)`` (a generator function, importable by name on the cluster) as one
    Ray task per payload; yield the items of all tasks as they arrive (completion order). ``blobs``
    are put into the object store once and handed to every task. Call inside :func:`ray_session`.
    A task that fails raises here (its ArtifactError as an ArtifactError); the other tasks are
    cancelled when this generator is closed early or raises."""
    import ray  # noqa: PLC0415 - optional dependency, only for this backend

    refs = [ray.put(b) for b in blobs]
    remote = ray.remote(num_cpus=num_cpus)(_run_shard)
    pending = [remote.remote(fn, p, *refs) for p in payloads]
    first = {id(g): True for g in pending}
    mine = code_version()
    try:
        while pending:
            ready, _ = ray.wait(pending, num_returns=1)
            for gen in ready:
                try:
                    ref = next(gen)
                except StopIteration:
                    pending.remove(gen)
                    continue
                try:
                    item = ray.get(ref)
                except ray.exceptions.RayTaskError as e:
                    raise _unwrap(e) from None
                if first.pop(id(gen), False):
                    theirs = item.get("peract_version") if isinstance(item, dict) else None
                    if theirs != mine:
                        raise ArtifactError(f"the Ray cluster runs peract {theirs}, this is peract {mine}; "
                                            "install the same peract on every node")
                    continue
                yield item
    finally:
        for gen in pending:
            with contextlib.suppress(Exception):
                ray.cancel(gen)
