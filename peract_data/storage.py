"""Artifact storage primitives shared by every stage.

An *artifact* is a folder written by one stage: its data plus ``manifest.json`` (what it is, the
resolved config, the content ids of its inputs, a summary). Artifacts are written atomically:

* everything goes into a temporary sibling folder ``<out>.tmp-<pid>-<token>`` (same filesystem),
  marked as this toolkit's (:func:`make_temporary`) so that a killed run's is removed, and nothing else;
* ``manifest.json`` is the last file written inside it;
* the folder is ``os.replace``d onto ``<out>`` only when complete. An existing ``<out>`` is
  refused unless ``overwrite=True``; even then the old folder is only moved aside (and deleted)
  after the new one is complete, never before.

Zarr arrays are always created through :func:`create_array`: directory stores only, Blosc/zstd and
a Crc32c checksum on every chunk, ``write_empty_chunks=True`` so every chunk exists on disk and a
missing file can be told from data that happens to equal the fill value. :func:`verify_store`
checks that every expected chunk (shard file, and every inner chunk inside it) is there.

Reading is checked too: :func:`read_manifest` recomputes the content id, :func:`check_attributes`
compares a store's group attributes with the manifest's checksum, :func:`chunk_errors` turns a
chunk that fails to decode into a one-line error. Outputs never overlap inputs
(:func:`check_no_overlap`), a folder being written is locked (:func:`locked_folder`), and the
temporary folders of killed runs are removed on the next run (:func:`remove_stale`).
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import math
import os
import re
import secrets
import shutil
import stat
import sys
from dataclasses import asdict, fields, is_dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from .errors import ArtifactError

__all__ = [
    "ArtifactError", "MANIFEST_NAME", "code_version", "canonical_json", "canonical_sha256", "content_id",
    "make_manifest", "write_manifest", "read_manifest", "check_output", "atomic_artifact",
    "commit_folder", "open_group", "create_array", "verify_store", "SHARD_FRAMES",
    "identity_of", "attributes_sha256", "check_attributes", "check_writable", "check_no_overlap", "write_error",
    "locked_folder", "lock_holder", "remove_stale", "remove_stale_siblings", "chunk_errors",
    "make_temporary", "mark_temporary", "unmark_temporary", "temporary_name", "TEMPORARY_MARKER",
    "atomic_file", "write_atomic", "write_json_atomic",
]

MANIFEST_NAME = "manifest.json"
LOCK_NAME = "lock"
MANIFEST_FIELDS = ("kind", "schema_version", "content_id", "created_by", "config", "inputs", "summary")
CONTENT_ID_CHARS = 16
TEMPORARY_MARKER = ".peract-temporary"
"""File inside a temporary folder this toolkit made (:func:`make_temporary`): its creator and token."""
PID_LIMIT = 4194304
"""The largest pid Linux hands out (``PID_MAX_LIMIT``, the ceiling of ``/proc/sys/kernel/pid_max``)."""
NON_IDENTITY_FIELDS = ("workers", "backend", "image_writer_threads", "merged_from", "source_path")
"""Config fields that cannot change an artifact's data (how a run executes; where its inputs were
read or merged from, when their bytes are hashed): left out of its content id."""
ATTRIBUTES_SHA256 = "attributes_sha256"
"""Manifest field: sha256 of the canonical JSON of the zarr store's group attributes."""
SHARD_FRAMES = 64  # frames per shard file on the time axis (see docs/data-format.md)


# ---------------------------------------------------------------------------------------------
# Manifests and content ids
# ---------------------------------------------------------------------------------------------

def code_version() -> str:
    """The installed ``peract`` version (``0+unknown`` when not installed)."""
    try:
        from importlib.metadata import PackageNotFoundError, version
        try:
            return version("peract")
        except PackageNotFoundError:
            return "0+unknown"
    except Exception:  # pragma: no cover
        return "0+unknown"


def _jsonable(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(asdict(obj))
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise TypeError(f"manifest keys must be strings, got {k!r}")
            out[k] = _jsonable(v)
        return out
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (str, int, float, bool)):
        if isinstance(obj, float) and not math.isfinite(obj):
            raise TypeError(f"non-finite float {obj!r} in manifest")
        return obj
    raise TypeError(f"cannot store {type(obj).__name__} in a manifest: {obj!r}")


def canonical_json(obj: Any) -> str:
    """Deterministic JSON: sorted keys, no whitespace, tuples as lists, numpy scalars as numbers."""
    return json.dumps(_jsonable(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=False)


def content_id(config: Mapping[str, Any], code_version: str, inputs: Mapping[str, str] | None = None) -> str:
    """sha256 (first 16 hex digits) of the canonical JSON of config, code version and input ids."""
    payload = canonical_json({"config": config, "code_version": code_version, "inputs": dict(inputs or {})})
    return hashlib.sha256(payload.encode("ascii")).hexdigest()[:CONTENT_ID_CHARS]


def identity_of(config: Mapping[str, Any]) -> dict:
    """What an artifact's content id hashes: its config minus :data:`NON_IDENTITY_FIELDS`."""
    return {k: v for k, v in config.items() if k not in NON_IDENTITY_FIELDS}


def flat_config(config) -> dict:
    """``asdict(config)`` with a nested config's fields in its place, in field order: how a stage
    records a config whose nested part its options and manifests name flat (``peract keyframe``'s
    heuristic), so that nesting it changed no content id."""
    out: dict[str, Any] = {}
    for f in fields(config):
        value = getattr(config, f.name)
        items = asdict(value) if is_dataclass(value) else {f.name: value}
        if set(items) & set(out):
            raise ValueError(f"{type(config).__name__}: {sorted(set(items) & set(out))} named twice when flattened")
        out.update(items)
    return out


def canonical_sha256(obj: Any) -> str:
    """sha256 (hex) of :func:`canonical_json` of ``obj``: one hash for equal settings, whatever their key order."""
    return hashlib.sha256(canonical_json(obj).encode("ascii")).hexdigest()


def attributes_sha256(attrs: Mapping[str, Any]) -> str:
    """sha256 of the canonical JSON of a zarr group's attributes (goals, tasks, cameras, ...)."""
    return canonical_sha256(dict(attrs))


def make_manifest(kind: str, config: Mapping[str, Any], *, schema_version: int,
                  inputs: Mapping[str, str] | None = None, summary: Mapping[str, Any] | None = None,
                  identity: Mapping[str, Any] | None = None, version: str | None = None,
                  store: str | os.PathLike | None = None) -> dict:
    """Build a manifest dict. The content id hashes :func:`identity_of` the config (``identity``, if
    given, must equal it). ``store``: the artifact's zarr store, whose group attributes the
    manifest then covers by a checksum (readers verify it: :func:`check_attributes`)."""
    version = version or code_version()
    inputs = dict(inputs or {})
    cfg = _jsonable(config)
    ident = identity_of(cfg)
    if identity is not None and canonical_json(identity) != canonical_json(ident):
        raise ArtifactError("internal error: a manifest's identity must be its config minus "
                            f"{', '.join(NON_IDENTITY_FIELDS)}")
    manifest = {
        "kind": kind,
        "schema_version": int(schema_version),
        "content_id": content_id(ident, version, inputs),
        "created_by": f"peract {version}",
        "config": cfg,
        "inputs": inputs,
        "summary": _jsonable(dict(summary or {})),
    }
    if store is not None:
        manifest[ATTRIBUTES_SHA256] = attributes_sha256(open_group(store, "r").attrs)
    return manifest


def check_attributes(manifest: Mapping[str, Any] | None, attrs: Mapping[str, Any], store: str | os.PathLike) -> None:
    """ArtifactError if ``attrs`` (the group attributes of ``store``) differ from what the manifest's
    checksum covers, or the manifest has no checksum: without it edited goals would pass (artifacts
    written before 2026-12-18 have none and are refused too, naming the fix). A store read without
    a manifest (a stage's own scratch store) is not checked."""
    if manifest is None:
        return
    expected = manifest.get(ATTRIBUTES_SHA256)
    if not isinstance(expected, str):
        raise ArtifactError(f"{store}: the manifest has no {ATTRIBUTES_SHA256} (removed, or written before 2026-12-18), "
                            "so its group attributes cannot be verified; regenerate the artifact")
    if attributes_sha256(attrs) != expected:
        raise ArtifactError(f"{store}: the group attributes (zarr.json) do not match the checksum in the manifest; "
                            "they were edited or damaged, regenerate the artifact")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _temporary_sibling(path: Path) -> Path:
    """A name beside ``path`` no other writer uses (pid + random token), hidden, with ``path``'s
    suffix (writers such as matplotlib pick the format from it)."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}{path.suffix}")


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` for a writer that needs a file name (``savefig``, a
    Rerun ``.rrd``); when the block succeeds the file is fsynced and ``os.replace``d onto
    ``path``, so readers see the old file or the complete new one; on failure it is removed."""
    path = Path(path)
    tmp = _temporary_sibling(path)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_atomic(path: str | os.PathLike, data: bytes | str) -> None:
    """Write ``data`` (str: UTF-8) to ``path`` through :func:`atomic_file`."""
    with atomic_file(path) as tmp:
        tmp.write_bytes(data.encode("utf-8") if isinstance(data, str) else data)


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON to ``path`` through :func:`write_atomic`."""
    write_atomic(path, json.dumps(_jsonable(obj), indent=2, sort_keys=True, allow_nan=False) + "\n")


def write_manifest(folder: str | os.PathLike, manifest: Mapping[str, Any]) -> Path:
    """Write ``manifest.json`` into ``folder`` (call it last, after all data is written)."""
    missing = [k for k in MANIFEST_FIELDS if k not in manifest]
    if missing:
        raise ArtifactError(f"internal error: manifest lacks {', '.join(missing)}")
    path = Path(folder) / MANIFEST_NAME
    write_json_atomic(path, manifest)
    return path


def read_manifest(path: str | os.PathLike, kind: str | None = None) -> dict:
    """Read an artifact's manifest; clear ArtifactErrors for a missing, incomplete or foreign folder."""
    path = Path(path)
    if path.name == MANIFEST_NAME and path.is_file():
        path = path.parent
    if not path.exists():
        hint = ""
        partial = path.with_name(path.name + ".partial")
        if partial.exists():
            hint = f" (an interrupted run left {partial}; rerun it with --resume)"
        raise ArtifactError(f"no artifact at {path}: it does not exist{hint}; check the path")
    if not path.is_dir():
        raise ArtifactError(f"{path} is a file, not an artifact folder; point at the folder a peract stage wrote")
    mpath = path / MANIFEST_NAME
    if not mpath.is_file():
        if path.name.endswith(".partial") or ".tmp-" in path.name:
            raise ArtifactError(f"{path} is an unfinished run's working folder, not an artifact; "
                                "rerun the stage (with --resume) to finish it")
        raise ArtifactError(f"{path} is not a peract artifact (no {MANIFEST_NAME}); "
                            "point at a folder written by a peract stage")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{mpath} is unreadable ({e}); the artifact is damaged, regenerate it") from None
    if not isinstance(manifest, dict) or not str(manifest.get("created_by", "")).startswith("peract "):
        raise ArtifactError(f"{mpath} was not written by peract; point at a folder written by a peract stage")
    missing = [k for k in MANIFEST_FIELDS if k not in manifest]
    if missing:
        raise ArtifactError(f"{mpath} lacks {', '.join(missing)}; the artifact is damaged, regenerate it")
    _check_manifest(mpath, manifest)
    if kind is not None and manifest["kind"] != kind:
        raise ArtifactError(f"{path} is a {manifest['kind']!r} artifact, expected {kind!r}; "
                            f"point at a {kind} artifact")
    return manifest


def _check_manifest(mpath: Path, m: dict) -> None:
    """Field types, and the content id against the config, inputs and version it hashes."""
    types = {"kind": str, "schema_version": int, "content_id": str, "created_by": str, "config": dict,
             "inputs": dict, "summary": dict}
    bad = [k for k, t in types.items() if not isinstance(m[k], t) or isinstance(m[k], bool)]
    if not bad and not all(isinstance(k, str) and isinstance(v, str) for k, v in m["inputs"].items()):
        bad = ["inputs"]
    if bad:
        raise ArtifactError(f"{mpath}: {', '.join(f'{k} is {type(m[k]).__name__}' for k in bad)}; "
                            "the artifact is damaged, regenerate it")
    try:
        expected = content_id(identity_of(m["config"]), m["created_by"].split(" ", 1)[1], m["inputs"])
    except (TypeError, ValueError, IndexError):
        expected = None
    if expected != m["content_id"]:
        raise ArtifactError(f"{mpath}: content id {m['content_id']} does not match its config and inputs "
                            f"({expected}); the manifest was edited or damaged, regenerate the artifact")


# ---------------------------------------------------------------------------------------------
# Atomic artifact folders
# ---------------------------------------------------------------------------------------------

def disk_bytes(path: str | os.PathLike) -> int:
    """Bytes of every file under ``path`` (files that vanish meanwhile are skipped)."""
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(root, f))
            except OSError:
                pass
    return total


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists():
        if p.parent == p:
            break
        p = p.parent
    return p


def check_output(out: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Validate an output path without writing anything; returns it as an absolute Path.

    Raises ArtifactError if ``out`` exists and ``overwrite`` is False, or if its parent cannot hold
    a new folder (a file in the way, no write permission).
    """
    out = Path(os.path.abspath(os.fspath(out)))
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise ArtifactError(f"output {out} already exists; pass --overwrite to replace it or choose another --out")
        if not out.is_dir():
            raise ArtifactError(f"output {out} exists and is not a folder; remove it or choose another --out")
    check_writable(out, anchor=out.parent)
    return out


def check_writable(out: str | os.PathLike, *, anchor: str | os.PathLike | None = None) -> None:
    """ArtifactError unless ``out`` (a folder to create or fill) can be written: its nearest
    existing folder (from ``anchor``, default ``out`` itself) accepts a new entry."""
    anchor = _nearest_existing(Path(os.path.abspath(os.fspath(anchor if anchor is not None else out))))
    if not anchor.is_dir():
        raise ArtifactError(f"cannot write {out}: {anchor} is not a folder; choose another --out")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise ArtifactError(f"cannot write {out}: no write permission in {anchor}; choose another --out")
    probe = anchor / f".peract-probe-{os.getpid()}-{secrets.token_hex(4)}"
    try:  # permissions do not tell a read-only filesystem (or root) apart
        os.mkdir(probe)
        os.rmdir(probe)
    except OSError as e:
        raise ArtifactError(f"cannot write {out}: {e.strerror or e} ({anchor}); choose a writable --out") from None


def check_no_overlap(out: str | os.PathLike, inputs: Mapping[str, str | os.PathLike | None],
                     option: str = "--out") -> None:
    """ArtifactError if ``out`` is, lies inside or contains one of ``inputs`` ({what: path}):
    writing it would destroy or change that input."""
    o = Path(os.path.realpath(out))
    for what, path in inputs.items():
        if path is None:
            continue
        i = Path(os.path.realpath(path))
        if o == i or i in o.parents:
            where = "is" if o == i else "lies inside"
            raise ArtifactError(f"{option} {out} {where} the input {what} {path}; choose another {option}")
        if o in i.parents:
            raise ArtifactError(f"{option} {out} contains the input {what} {path}; choose another {option}")


def write_error(e: OSError, out: str | os.PathLike) -> ArtifactError:
    """The one-line ArtifactError for an OSError met while writing ``out`` (disk full, read-only, ...)."""
    fix = "free some space or choose another --out" if e.errno == errno.ENOSPC else "choose a writable --out"
    where = f" ({e.filename})" if e.filename else ""
    return ArtifactError(f"cannot write {out}: {e.strerror or e}{where}; {fix}")


def _process_start(pid: int) -> str | None:
    """The start time of process ``pid`` (clock ticks after boot, ``/proc/<pid>/stat`` field 22),
    None when there is no such process or no ``/proc``: with the pid it names one process for good."""
    try:
        line = Path(f"/proc/{pid}/stat").read_text()
    except (OSError, ValueError):
        return None
    return line.rsplit(")", 1)[-1].split()[19]


def _creator_running(pid: int, start: str | None) -> bool:
    """Whether the process that recorded (``pid``, ``start``) may still run; a pid outside the
    kernel's range never named a process of ours, so whatever carries it is treated as running."""
    if not 0 < pid <= PID_LIMIT:
        return True
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process
        return True
    return start is None or _process_start(pid) in (None, start)


def make_temporary(path: str | os.PathLike, token: str) -> Path:
    """Create the folder ``path`` with a :data:`TEMPORARY_MARKER` inside naming this process (pid,
    start time) and ``token`` (the random part of its name): :func:`remove_stale` removes only
    folders it can prove this toolkit made this way."""
    path = Path(path)
    path.mkdir()
    mark_temporary(path, token)
    return path


def mark_temporary(path: str | os.PathLike, token: str) -> None:
    """Write :func:`make_temporary`'s marker into the existing folder ``path``."""
    marker = {"pid": os.getpid(), "start": _process_start(os.getpid()), "token": token}
    (Path(path) / TEMPORARY_MARKER).write_text(json.dumps(marker))


def unmark_temporary(path: str | os.PathLike) -> None:
    """Remove :func:`make_temporary`'s marker: ``path`` is about to become an artifact."""
    with contextlib.suppress(FileNotFoundError):
        (Path(path) / TEMPORARY_MARKER).unlink()


def _temporary_of_dead_run(path: Path, pid: int, token: str | None) -> bool:
    """Whether the folder ``path`` holds the marker of :func:`make_temporary` for ``pid`` and
    ``token`` (a regular file, not a link) and the process that wrote it is gone."""
    marker = path / TEMPORARY_MARKER
    try:
        if not stat.S_ISREG(os.lstat(marker).st_mode) or token is None:
            return False
        m = json.loads(marker.read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(m, dict) or m.get("pid") != pid or m.get("token") != token:
        return False
    start = m.get("start")
    return not _creator_running(pid, start if isinstance(start, str) else None)


def remove_stale(folder: str | os.PathLike, pattern: str) -> list[Path]:
    """Delete the entries of ``folder`` whose name matches ``pattern`` (a regex with a ``pid`` and,
    for folders, a ``token`` group) and whose creator is gone: the temporary folders of killed runs
    (only those that carry :func:`make_temporary`'s marker) and their temporary links. Says so on stderr."""
    folder = Path(folder)
    removed = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return removed
    rx = re.compile(pattern)
    for p in sorted(entries):
        m = rx.fullmatch(p.name)
        if m is None:
            continue
        pid, token = int(m.group("pid")), m.groupdict().get("token")
        if p.is_symlink():  # a link of ours: removing it never touches what it points at
            if _creator_running(pid, None):
                continue
            with contextlib.suppress(OSError):
                p.unlink()
        elif p.is_dir() and _temporary_of_dead_run(p, pid, token):
            shutil.rmtree(p, ignore_errors=True)
        else:
            continue
        if not p.exists() and not p.is_symlink():
            removed.append(p)
            print(f"note: removed {p}, left by a killed run (pid {pid})", file=sys.stderr)
    return removed


def temporary_name(out: Path, kind: str = "tmp") -> tuple[Path, str]:
    """(``<out>.<kind>-<pid>-<token>``, token): a sibling of ``out`` no other writer uses."""
    token = secrets.token_hex(4)
    return out.with_name(f"{out.name}.{kind}-{os.getpid()}-{token}"), token


def remove_stale_siblings(out: str | os.PathLike) -> list[Path]:
    """:func:`remove_stale` for the ``<out>.tmp-<pid>-<token>`` / ``<out>.old-<pid>-<token>`` siblings of ``out``."""
    out = Path(os.path.abspath(os.fspath(out)))
    return remove_stale(out.parent, re.escape(out.name) + r"\.(?:tmp|old)-(?P<pid>\d+)-(?P<token>[0-9a-f]+)")


def _open_lock(folder: Path, flags: int) -> int:
    """Open ``folder/lock`` without following a link (``O_NOFOLLOW``; ``O_NONBLOCK`` so that a FIFO
    cannot hang us); ArtifactError unless it is a regular file of one name, so that writing our pid
    into it never changes a file elsewhere."""
    path = folder / LOCK_NAME
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o644)
    except OSError as e:
        if e.errno in (errno.ELOOP, errno.EISDIR):
            what = "a link" if e.errno == errno.ELOOP else "a folder"
            raise ArtifactError(f"{path} is {what}, not peract's lock file; remove it") from None
        raise
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
        os.close(fd)
        what = "a hard link to another file" if stat.S_ISREG(st.st_mode) else "not a regular file"
        raise ArtifactError(f"{path} is {what}, not peract's lock file; remove it")
    return fd


def lock_holder(folder: str | os.PathLike) -> str | None:
    """The pid (as recorded) of the process holding ``folder``'s lock, or None when it is free."""
    import fcntl

    try:
        fd = _open_lock(Path(folder), os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            return os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        return None
    finally:
        os.close(fd)


@contextlib.contextmanager
def locked_folder(folder: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive lock on ``folder`` (flock on ``folder/lock``, a regular file that records
    this pid) while the block runs; ArtifactError naming the holder when another process has it."""
    import fcntl

    folder = Path(folder)
    try:
        fd = _open_lock(folder, os.O_RDWR | os.O_CREAT)
    except OSError as e:
        raise write_error(e, folder) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise ArtifactError(f"another peract process (pid {holder}) is writing {folder}; "
                                "wait for it to finish or choose another --out") from None
        with contextlib.suppress(OSError):  # a full disk: the lock holds, only its holder goes unnamed
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)


def make_dirs(path: Path, *, for_out: str | os.PathLike | None = None) -> None:
    """``mkdir -p`` that reports failures as ArtifactError (naming ``for_out`` if given, the
    output the folder is for) and removes what it created on failure."""
    created: list[Path] = []
    p = Path(path)
    todo = []
    while not p.exists():
        todo.append(p)
        if p.parent == p:
            break
        p = p.parent
    try:
        for d in reversed(todo):
            os.mkdir(d)
            created.append(d)
    except OSError as e:
        for d in reversed(created):
            with contextlib.suppress(OSError):
                os.rmdir(d)
        target = path if for_out is None else for_out
        raise ArtifactError(f"cannot write {target}: {e.strerror or e} ({d}); choose a writable --out") from None


def commit_folder(tmp: str | os.PathLike, out: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Move a finished folder ``tmp`` onto ``out`` (same filesystem).

    ``tmp`` must hold ``manifest.json``. An existing ``out`` is moved aside only once ``tmp`` is
    complete, then ``tmp`` takes its place and the old folder is deleted.
    """
    tmp, out = Path(tmp), Path(out)
    if not (tmp / MANIFEST_NAME).is_file():
        raise ArtifactError(f"internal error: {tmp} has no {MANIFEST_NAME}; an artifact is committed only after its manifest")
    _fsync_dir(tmp)
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise ArtifactError(f"output {out} already exists; pass --overwrite to replace it or choose another --out")
        old, token = temporary_name(out, "old")
        unmark_temporary(tmp)
        os.rename(out, old)
        try:
            os.replace(tmp, out)
        except OSError:
            os.rename(old, out)
            raise
        mark_temporary(old, token)  # a kill from here on leaves a folder the next run may remove
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink(missing_ok=True)
    else:
        unmark_temporary(tmp)
        try:
            os.replace(tmp, out)
        except OSError as e:
            raise ArtifactError(f"cannot move the finished artifact to {out}: {e.strerror or e}; "
                                "another process may have created it, choose another --out") from None
    _fsync_dir(out.parent)
    return out


@contextlib.contextmanager
def atomic_artifact(out: str | os.PathLike, *, overwrite: bool = False,
                    tmp: str | os.PathLike | None = None, keep_tmp_on_error: bool = False) -> Iterator[Path]:
    """Context manager yielding a temporary folder to write an artifact into.

    On normal exit the folder must contain ``manifest.json`` (write it last, with
    :func:`write_manifest`); it is then moved onto ``out``. On an exception the temporary folder
    is deleted (unless ``keep_tmp_on_error``) and ``out`` is left untouched.
    """
    out = check_output(out, overwrite=overwrite)
    remove_stale_siblings(out)
    tmp_path, token = (Path(tmp), None) if tmp is not None else temporary_name(out)
    if tmp_path.parent != out.parent:
        raise ArtifactError(f"internal error: temporary folder {tmp_path} must be a sibling of {out}")
    make_dirs(out.parent, for_out=out)
    try:
        if token is None:
            tmp_path.mkdir(exist_ok=True)
        else:
            make_temporary(tmp_path, token)
    except OSError as e:
        raise ArtifactError(f"cannot write {out}: {e.strerror or e}; choose a writable --out") from None
    try:
        yield tmp_path
        commit_folder(tmp_path, out, overwrite=overwrite)
    except BaseException as e:
        if not keep_tmp_on_error:
            shutil.rmtree(tmp_path, ignore_errors=True)
        if isinstance(e, OSError):  # disk full, read-only: one line, nothing left
            raise write_error(e, out) from None
        raise


# ---------------------------------------------------------------------------------------------
# Zarr helpers
# ---------------------------------------------------------------------------------------------

def _settle_zarr() -> None:
    """Wait for the other reads of a zarr call that failed, so that none is left pending (asyncio's
    "Task was destroyed but it is pending!" at exit, once per chunk)."""
    import asyncio

    from zarr.core import sync as zsync

    loop = zsync.loop[0]
    if loop is None or loop.is_closed():
        return

    async def drain():
        me = asyncio.current_task()
        await asyncio.gather(*[t for t in asyncio.all_tasks() if t is not me], return_exceptions=True)
    with contextlib.suppress(Exception):
        zsync.sync(drain(), loop=loop, timeout=60)


@contextlib.contextmanager
def chunk_errors(label: str) -> Iterator[None]:
    """Turn a chunk that fails to decode (checksum mismatch, truncated or garbled data) into a
    one-line ArtifactError naming ``label`` (the store and array)."""
    try:
        yield
    except ArtifactError:
        raise
    except (ValueError, RuntimeError, OSError, EOFError) as e:
        _settle_zarr()
        msg = str(e).splitlines()[0] if str(e) else ""
        raise ArtifactError(f"{label}: a chunk is corrupt ({type(e).__name__}: {msg}); "
                            "the artifact is damaged, regenerate it") from None


def open_group(path: str | os.PathLike, mode: str = "r"):
    """Open a zarr v3 group in a directory store. ``mode``: 'r' (read only), 'w-' (create, fail
    if it exists), 'r+' (read/write existing)."""
    import zarr
    from zarr.storage import LocalStore

    path = Path(path)
    if mode == "r":
        if not (path / "zarr.json").is_file():
            raise ArtifactError(f"{path} is not a zarr v3 store (no zarr.json); the artifact is incomplete, regenerate it")
        return zarr.open_group(store=LocalStore(path, read_only=True), mode="r")
    return zarr.open_group(store=LocalStore(path), mode=mode, zarr_format=3)


def compressors_for(dtype: np.dtype | str) -> list:
    from zarr.codecs import BloscCodec, Crc32cCodec

    dtype = np.dtype(dtype)
    shuffle = "shuffle" if dtype.itemsize > 1 else "noshuffle"
    return [BloscCodec(cname="zstd", clevel=3, shuffle=shuffle, typesize=dtype.itemsize), Crc32cCodec()]


def create_array(group, name: str, *, shape: tuple[int, ...], dtype, chunks: tuple[int, ...],
                 shards: tuple[int, ...] | None = None, fill_value=0, attributes: dict | None = None):
    """Create a zarr array with Blosc(zstd, clevel 3) + Crc32c and every chunk written to disk."""
    dtype = np.dtype(dtype)
    return group.create_array(
        name, shape=tuple(int(s) for s in shape), dtype=dtype, chunks=tuple(int(c) for c in chunks),
        shards=None if shards is None else tuple(int(s) for s in shards),
        compressors=compressors_for(dtype), fill_value=fill_value,
        attributes=attributes or {}, config={"write_empty_chunks": True},
    )


def _sharding_codec(array):
    from zarr.codecs import ShardingCodec

    codecs = array.metadata.codecs
    if len(codecs) == 1 and isinstance(codecs[0], ShardingCodec):
        return codecs[0]
    return None


def _check_shard_index(fpath: Path, codec, shard_coords: tuple[int, ...], shape: tuple[int, ...],
                       shard_shape: tuple[int, ...], label: str) -> None:
    """Parse a shard's index (offsets/lengths of its inner chunks, crc32c-protected) and check that
    every inner chunk inside the array's bounds is present and lies inside the file."""
    import google_crc32c
    from zarr.codecs import Crc32cCodec

    inner = tuple(codec.chunk_shape)
    per_shard = tuple(s // c for s, c in zip(shard_shape, inner))
    n = int(np.prod(per_shard))
    has_crc = any(isinstance(c, Crc32cCodec) for c in codec.index_codecs)
    index_size = 16 * n + (4 if has_crc else 0)
    size = fpath.stat().st_size
    if size < index_size:
        raise ArtifactError(f"{label}: shard file {fpath} is truncated ({size} bytes); the artifact is damaged, regenerate it")
    at_end = str(getattr(codec.index_location, "value", codec.index_location)) == "end"
    with open(fpath, "rb") as f:
        if at_end:
            f.seek(size - index_size)
        raw = f.read(index_size)
    body = raw[:16 * n]
    if has_crc:
        stored = int.from_bytes(raw[16 * n:], "little")
        if google_crc32c.value(body) != stored:
            raise ArtifactError(f"{label}: shard {fpath} has a corrupt index (checksum mismatch); "
                                "the artifact is damaged, regenerate it")
    table = np.frombuffer(body, dtype="<u8").reshape(per_shard + (2,))
    missing_marker = np.uint64(2**64 - 1)
    data_end = size - index_size if at_end else size
    data_start = 0 if at_end else index_size
    for local in np.ndindex(*per_shard):
        glob = tuple(s * p + l for s, p, l in zip(shard_coords, per_shard, local))
        if any(g * c >= dim for g, c, dim in zip(glob, inner, shape)):
            continue  # inner chunk beyond the array's edge: never written
        off, length = table[local]
        if off == missing_marker:
            raise ArtifactError(f"{label}: chunk {glob} is missing from shard {fpath}; "
                                "the artifact is damaged, regenerate it")
        if int(off) < data_start or int(off) + int(length) > data_end:
            raise ArtifactError(f"{label}: chunk {glob} points outside shard {fpath} (truncated?); "
                                "the artifact is damaged, regenerate it")


def _check_node_metadata(root: Path) -> None:
    """ArtifactError naming the file unless every group and array folder of the store holds a
    readable ``zarr.json``: zarr reports a missing one as a KeyError and a damaged one as a JSON
    traceback, later, on first use."""
    todo = [root]
    while todo:
        folder = todo.pop()
        meta = folder / "zarr.json"
        try:
            node_type = json.loads(meta.read_text(encoding="utf-8"))["node_type"]
        except FileNotFoundError:
            raise ArtifactError(f"{meta} is missing; the artifact is damaged, regenerate it") from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ArtifactError(f"{meta} is unreadable ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
                                "the artifact is damaged, regenerate it") from None
        if node_type == "group":
            todo += sorted(p for p in folder.iterdir() if p.is_dir())


def verify_store(path: str | os.PathLike, *, deep: bool = False, inner: bool = True) -> dict:
    """Check that every array of a zarr store has all its chunk files.

    For each array: every chunk (or shard) file of its chunk grid must exist; for sharded arrays
    with ``inner=True`` every inner chunk must be listed in the shard's index (checksum verified).
    ``deep=True`` also reads and decodes every chunk, which verifies each chunk's crc32c.
    Returns ``{"arrays": n, "files": n}``; raises ArtifactError naming the array and chunk.
    """
    path = Path(path)
    group = open_group(path, "r")
    _check_node_metadata(path)
    n_arrays = n_files = 0
    import zarr

    arrays = [(name, node) for name, node in group.members(max_depth=None) if isinstance(node, zarr.Array)]
    for name, array in sorted(arrays, key=lambda t: t[0]):
        n_arrays += 1
        label = f"{path.name}/{name}"
        shape = tuple(array.shape)
        outer = tuple(array.metadata.chunk_grid.chunk_shape)
        codec = _sharding_codec(array)
        grid = tuple(math.ceil(s / c) for s, c in zip(shape, outer))
        adir = path / name
        for coords in np.ndindex(*grid):
            key = array.metadata.encode_chunk_key(tuple(int(c) for c in coords))
            fpath = adir / key
            if not fpath.is_file():
                what = "shard" if codec is not None else "chunk"
                raise ArtifactError(f"{label}: {what} {tuple(int(c) for c in coords)} is missing ({fpath}); "
                                    "the artifact is damaged, regenerate it")
            n_files += 1
            if codec is not None and inner:
                _check_shard_index(fpath, codec, tuple(int(c) for c in coords), shape, outer, label)
        if deep and all(s > 0 for s in shape):
            step = max(outer[0], 1) if outer else 1
            start = 0
            try:
                if not shape:
                    array[...]
                for start in range(0, shape[0] if shape else 0, step):
                    array[start:start + step]
            except Exception as e:  # checksum mismatch, decompression failure
                _settle_zarr()
                raise ArtifactError(f"{label}: chunk data near index {start} is corrupt ({type(e).__name__}: {e}); "
                                    "the artifact is damaged, regenerate it") from None
    return {"arrays": n_arrays, "files": n_files}
