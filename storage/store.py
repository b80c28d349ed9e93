"""The artifact store: one directory per computed artifact, manifest last, verified on every read.

Layout under a root (a local path or an fsspec URL such as ``memory://x`` or ``s3://bucket/x``)::

    <root>/scenes/<scene>/<stage>/<key>/<payload files>
    <root>/scenes/<scene>/<stage>/<key>/manifest.json

An artifact *exists* only when its manifest exists, validates against the manifest schema
(:class:`storage.schema.Manifest`), and every payload file it lists has the listed size and sha256.
Anything else (no manifest, a missing or truncated payload, an unreadable or schema-invalid
manifest) is *corrupt or partial*: :meth:`ArtifactStore.check` says so (the stage task then
recomputes it, tasks.common.run_stage), and nothing ever decodes such a payload.

Writes (local roots): the whole artifact is written into a private temporary directory
``<stage>/.tmp-<key>-<random>/`` (payload files first, manifest last) and that directory is
renamed onto ``<key>/`` in one ``rename``; a crash leaves only a ``.tmp-`` directory, which readers
never look at and :func:`gc` removes. When two processes write the same artifact at once, the
first rename wins and the second writer finds a valid artifact in place and discards its copy.
Object-store roots have no atomic directory rename: there each file is one PUT (atomic per
object), payloads first and the manifest last, and the sha256 check catches any mixture.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import os
import secrets
import shutil
import time
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Self

import fsspec
from fsspec.implementations.local import LocalFileSystem

from storage import schema
from storage.keys import validate_file_name, validate_key, validate_scene_id, validate_stage
from storage.schema import MANIFEST, MANIFEST_FORMAT

log = logging.getLogger("storage")

_TMP_PREFIX = ".tmp-"
_TRASH_PREFIX = ".trash-"


class CorruptArtifactWarning(UserWarning):
    """An artifact was found partial or corrupt; it is ignored and recomputed."""


class ArtifactError(RuntimeError):
    """An artifact could not be read as its manifest describes; the message names the file."""


class DiskFull(ArtifactError):
    """The artifact root's filesystem has no space left (ENOSPC, or a quota's EDQUOT).

    ``needed``: bytes the write that failed had to write, where known.
    """

    def __init__(self, message: str, needed: int | None = None) -> None:
        super().__init__(message)
        self.needed = needed

    def __reduce__(self) -> tuple:  # (crosses process boundaries: Dask workers, process runners)
        return type(self), (str(self), self.needed)


def is_disk_full(exc: BaseException | None) -> bool:
    """Whether ``exc`` (or an exception it was raised from) is a full disk or an exceeded quota."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, DiskFull) or (isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def mib(n: int | None) -> str:
    """A byte count for messages: ``12.3 MiB``."""
    return "? MiB" if n is None else f"{n / 2**20:.1f} MiB"


@dataclass(frozen=True)
class ArtifactRef:
    """A small, picklable pointer to one artifact; what tasks pass to each other.

    Attributes:
        stage: stage name (``views``, ``post-nms``, ...).
        scene: scene folder name (``0042``).
        key: 16 hex digits (storage.keys.artifact_key).
        uri: the artifact directory, as a local path or an fsspec URL.
    """

    stage: str
    scene: str
    key: str
    uri: str


@dataclass(frozen=True)
class ArtifactStatus:
    """Result of checking one artifact: ``state`` is ``valid``, ``missing`` or ``corrupt``."""

    state: str
    problem: str | None = None


def warn_corrupt(msg: str, stacklevel: int = 3) -> None:
    """Report a corrupt or partial artifact: a :class:`CorruptArtifactWarning` and the ``storage`` logger."""
    log.warning(msg)
    warnings.warn(msg, CorruptArtifactWarning, stacklevel=stacklevel)


def _os_problem(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def _now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class ArtifactStore:
    """Read and write artifacts under one root (local path or fsspec URL).

    Args:
        root: ``./artifacts``, ``/abs/path``, ``file:///abs/path``, ``memory://name``, ``s3://b/p``, ...
        storage_options: passed to fsspec for the URL's filesystem (credentials, endpoints).
    """

    def __init__(self, root: str | os.PathLike, storage_options: Mapping[str, Any] | None = None) -> None:
        root = os.fspath(root)
        if not root:
            raise ValueError("artifacts root: empty path")
        self.fs, path = fsspec.core.url_to_fs(root, **dict(storage_options or {}))
        self.local = isinstance(self.fs, LocalFileSystem)
        if self.local:
            path = os.path.abspath(path)
            _check_local_root(path)
        self.root_path = path.rstrip("/") or "/"
        #: The root as given back to users: a plain path when local, a URL otherwise.
        self.root = self.root_path if self.local else self.fs.unstrip_protocol(self.root_path)

    # ------------------------------------------------------------------ paths
    def _join(self, *parts: str) -> str:
        return "/".join([self.root_path, *parts]) if not self.local else os.path.join(self.root_path, *parts)

    def uri_of(self, path: str) -> str:
        """A filesystem path of this store as the user sees it (plain path or URL)."""
        return path if self.local else self.fs.unstrip_protocol(path)

    def scene_dir(self, scene: str) -> str:
        return self._join("scenes", validate_scene_id(scene))

    def stage_dir(self, scene: str, stage: str) -> str:
        return self._join("scenes", validate_scene_id(scene), validate_stage(stage))

    def artifact_dir(self, stage: str, scene: str, key: str) -> str:
        """Filesystem path of ``<root>/scenes/<scene>/<stage>/<key>`` after validating every part."""
        return self._join("scenes", validate_scene_id(scene), validate_stage(stage), validate_key(key))

    def ref(self, stage: str, scene: str, key: str) -> ArtifactRef:
        return ArtifactRef(stage, scene, key, self.uri_of(self.artifact_dir(stage, scene, key)))

    def runs_dir(self) -> str:
        return self._join("runs")

    def local_datasets_dir(self) -> str:
        """Local folder for generated datasets: ``<root>/datasets`` for a local root; for a URL root
        (datasets must be local files for the reader) ``$NVSGRASP_DATASETS`` or ``~/.cache/nvsgrasp/datasets``."""
        if self.local:
            return self._join("datasets")
        return os.environ.get("NVSGRASP_DATASETS") or os.path.join(
            os.path.expanduser("~"), ".cache", "nvsgrasp", "datasets")

    def join(self, *parts: str) -> str:
        """Path below the root; every part must be a safe single component."""
        return self._join(*[validate_file_name(p) for p in parts])

    # ------------------------------------------------------------------ reading
    def _read_manifest(self, adir: str) -> dict:
        """The manifest as parsed JSON, after validating it against :class:`storage.schema.Manifest`.

        Raises:
            ArtifactError: missing, unreadable, not JSON, or not a valid manifest (names the file).
        """
        mpath = f"{adir}/{MANIFEST}" if not self.local else os.path.join(adir, MANIFEST)
        try:
            raw = self.fs.cat_file(mpath)
        except FileNotFoundError:
            raise ArtifactError(f"{self.uri_of(mpath)}: missing") from None
        except OSError as exc:
            raise ArtifactError(f"{self.uri_of(mpath)}: cannot read ({_os_problem(exc)})") from None
        try:
            doc = json.loads(raw)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ArtifactError(f"{self.uri_of(mpath)}: not valid JSON ({exc})") from None
        problem = schema.check(schema.Manifest, doc)
        if problem:
            raise ArtifactError(f"{self.uri_of(mpath)}: not a valid artifact manifest ({problem})")
        return doc

    def _file(self, adir: str, name: str) -> str:
        validate_file_name(name)
        return os.path.join(adir, name) if self.local else f"{adir}/{name}"

    def check(self, stage: str, scene: str, key: str, verify_hash: bool = True) -> ArtifactStatus:
        """Is the artifact complete and intact?

        Args:
            verify_hash: hash every payload file (True) or compare sizes only (cheap, for listings).
        """
        adir = self.artifact_dir(stage, scene, key)
        mpath = self._file(adir, MANIFEST)
        if not self.fs.exists(mpath):
            if self.fs.exists(adir):
                return ArtifactStatus("corrupt", f"{self.uri_of(adir)}: has no {MANIFEST} (partial write)")
            return ArtifactStatus("missing")
        try:
            doc = self._read_manifest(adir)
        except (ArtifactError, OSError) as exc:
            return ArtifactStatus("corrupt", str(exc))
        if (doc.get("stage"), doc.get("scene"), doc.get("key")) != (stage, scene, key):
            return ArtifactStatus(
                "corrupt",
                f"{self.uri_of(mpath)}: describes {doc.get('stage')}/{doc.get('scene')}/{doc.get('key')}, "
                f"expected {stage}/{scene}/{key}",
            )
        for name, meta in doc["files"].items():
            fpath = self._file(adir, name)
            try:
                size = self.fs.size(fpath)
            except (FileNotFoundError, OSError):
                return ArtifactStatus("corrupt", f"{self.uri_of(fpath)}: payload file missing")
            if size != meta["size"]:
                return ArtifactStatus(
                    "corrupt", f"{self.uri_of(fpath)}: size {size} B, manifest says {meta['size']} B (truncated?)"
                )
            if verify_hash:
                try:
                    data = self.fs.cat_file(fpath)
                except OSError as exc:
                    return ArtifactStatus("corrupt", f"{self.uri_of(fpath)}: cannot read ({_os_problem(exc)})")
                if sha256_hex(data) != meta["sha256"]:
                    return ArtifactStatus("corrupt", f"{self.uri_of(fpath)}: sha256 does not match the manifest")
        return ArtifactStatus("valid")

    def manifest(self, ref: ArtifactRef) -> dict:
        """The artifact's manifest (not re-verified; use :meth:`read_bytes` for payloads)."""
        return self._read_manifest(self.artifact_dir(ref.stage, ref.scene, ref.key))

    def read_bytes(self, ref: ArtifactRef, name: str) -> bytes:
        """One payload file's bytes, verified against the manifest's sha256.

        Raises:
            ArtifactError: the file is not in the manifest, missing, or does not match it.
        """
        adir = self.artifact_dir(ref.stage, ref.scene, ref.key)
        doc = self._read_manifest(adir)
        fpath = self._file(adir, name)
        meta = doc["files"].get(name)
        if meta is None:
            raise ArtifactError(f"{self.uri_of(fpath)}: not a payload of this artifact (has {sorted(doc['files'])})")
        try:
            data = self.fs.cat_file(fpath)
        except FileNotFoundError:
            raise ArtifactError(f"{self.uri_of(fpath)}: payload file missing") from None
        if sha256_hex(data) != meta["sha256"]:
            raise ArtifactError(f"{self.uri_of(fpath)}: sha256 does not match the manifest (corrupt)")
        return data

    # ------------------------------------------------------------------ writing
    def save(
        self,
        stage: str,
        scene: str,
        key: str,
        files: Mapping[str, bytes],
        manifest: Mapping[str, Any] | None = None,
    ) -> ArtifactRef:
        """Write an artifact atomically and return its ref.

        Args:
            files: payload file name -> encoded bytes (storage.codecs).
            manifest: extra manifest fields (inputs, config, code_version, duration_s, summary).

        If a valid artifact with this key appears meanwhile (a concurrent writer), that one is kept.
        """
        adir = self.artifact_dir(stage, scene, key)
        if not files:
            raise ValueError(f"{self.uri_of(adir)}: an artifact needs at least one payload file")
        for name in files:
            if validate_file_name(name) == MANIFEST:
                raise ValueError(f"payload file name {MANIFEST!r} is reserved")
        doc = {
            "format": MANIFEST_FORMAT,
            **dict(manifest or {}),
            "stage": stage,
            "scene": scene,
            "key": key,
            "created": _now_iso(),
            "files": {n: {"size": len(b), "sha256": sha256_hex(b)} for n, b in files.items()},
        }
        mbytes = json.dumps(doc, indent=2, sort_keys=True, default=_json_default, allow_nan=False).encode()
        problem = schema.check(schema.Manifest, json.loads(mbytes))
        if problem:  # what is written must read back valid, or it would be recomputed forever
            raise ValueError(f"{self.uri_of(adir)}: manifest does not match the schema ({problem})")
        try:
            if self.local:
                self._save_local(adir, files, mbytes, stage, scene, key)
            else:
                self._save_remote(adir, files, mbytes)
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            size = sum(map(len, files.values())) + len(mbytes)
            raise DiskFull(f"artifacts {self.root}: no space left on device writing {scene}/{stage}/{key} "
                           f"({mib(size)} to write, {mib(self.free_bytes())} free)", needed=size) from exc
        return self.ref(stage, scene, key)

    def _save_local(self, adir: str, files: Mapping[str, bytes], mbytes: bytes, stage: str, scene: str, key: str) -> None:
        parent = os.path.dirname(adir)
        os.makedirs(parent, exist_ok=True)
        tmp = os.path.join(parent, f"{_TMP_PREFIX}{key}-{os.getpid()}-{secrets.token_hex(4)}")
        os.mkdir(tmp)
        try:
            for name, data in files.items():
                _write_synced(os.path.join(tmp, name), data)
            _write_synced(os.path.join(tmp, MANIFEST), mbytes)  # manifest last
            for _attempt in range(5):
                try:
                    os.rename(tmp, adir)  # atomic; fails if adir exists and is not empty
                    return
                except OSError:
                    if not os.path.exists(adir):
                        continue  # a corrupt one was just moved away by someone else: retry
                status = self.check(stage, scene, key)
                if status.state == "valid":
                    return  # a concurrent writer won; the artifacts are equivalent by key
                # Corrupt or partial in place: move it aside (atomic) and retry the rename.
                try:
                    os.rename(adir, os.path.join(parent, f"{_TRASH_PREFIX}{key}-{secrets.token_hex(4)}"))
                except OSError:
                    pass
            raise ArtifactError(f"{adir}: could not move the new artifact into place after 5 attempts")
        finally:
            if os.path.exists(tmp):
                shutil.rmtree(tmp, ignore_errors=True)
            for entry in os.listdir(parent):
                if entry.startswith(f"{_TRASH_PREFIX}{key}-"):
                    shutil.rmtree(os.path.join(parent, entry), ignore_errors=True)

    def _save_remote(self, adir: str, files: Mapping[str, bytes], mbytes: bytes) -> None:
        mpath = self._file(adir, MANIFEST)
        if self.fs.exists(mpath):
            self.fs.rm_file(mpath)  # no reader may pair an old manifest with new payloads
        self.fs.makedirs(adir, exist_ok=True)
        for name, data in files.items():
            self.fs.pipe_file(self._file(adir, name), data)
        self.fs.pipe_file(mpath, mbytes)

    def write_file(self, path: str, data: bytes) -> None:
        """Write one file atomically (temporary name + rename locally; one PUT on object stores)."""
        if self.local:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            tmp = f"{path}{_TMP_PREFIX}{secrets.token_hex(4)}"
            try:
                _write_synced(tmp, data)
                os.replace(tmp, path)
            except BaseException:
                with contextlib.suppress(OSError):
                    os.remove(tmp)  # (a full disk, an interrupt): no half-written file stays behind
                raise
        else:
            self.fs.makedirs(self.fs._parent(path), exist_ok=True)
            self.fs.pipe_file(path, data)

    # ------------------------------------------------------------------ enumeration
    def list_dirs(self, path: str) -> list[str]:
        """The names of the folders directly in ``path`` (a store path), sorted; none if it does not exist."""
        try:
            entries = self.fs.ls(path, detail=True)
        except (FileNotFoundError, NotADirectoryError):
            return []
        return sorted(e["name"].rstrip("/").rsplit("/", 1)[-1] for e in entries if e.get("type") == "directory")

    def iter_artifacts(self, scene: str | None = None, stage: str | None = None) -> Iterator[tuple[str, str, str]]:
        """(scene, stage, key) of every artifact directory (valid or not), sorted; temp dirs skipped."""
        scenes = [validate_scene_id(scene)] if scene is not None else self.list_dirs(self._join("scenes"))
        for sc in scenes:
            try:
                validate_scene_id(sc)
            except ValueError:
                continue
            stages = [validate_stage(stage)] if stage is not None else self.list_dirs(self._join("scenes", sc))
            for st in stages:
                for key in self.list_dirs(self._join("scenes", sc, st)):
                    try:
                        validate_key(key)
                    except ValueError:
                        continue
                    yield sc, st, key

    def leftovers(self) -> list[str]:
        """Temporary and trash directories of interrupted or lost writes."""
        out = []
        for sc in self.list_dirs(self._join("scenes")):
            for st in self.list_dirs(self._join("scenes", sc)):
                d = self._join("scenes", sc, st)
                out += [self._join("scenes", sc, st, n) for n in self.list_dirs(d)
                        if n.startswith((_TMP_PREFIX, _TRASH_PREFIX))]
        return out

    def remove(self, path: str) -> None:
        """Delete a directory or file below the root (nothing if it is already gone)."""
        if not (path == self.root_path or path.startswith(self.root_path.rstrip("/") + ("/" if not self.local else os.sep))):
            raise ValueError(f"{path}: not below the artifact root {self.root}")
        try:
            if self.local:
                shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
            else:
                self.fs.rm(path, recursive=True)
        except FileNotFoundError:
            pass

    def free_bytes(self) -> int | None:
        """Free bytes on the root's filesystem (local roots; None where the filesystem does not say)."""
        if not self.local:
            return None
        p = self.root_path
        while not os.path.exists(p) and os.path.dirname(p) != p:
            p = os.path.dirname(p)
        try:
            return shutil.disk_usage(p).free
        except OSError:
            return None

    def size_of(self, path: str) -> int:
        """Bytes of the files below ``path`` (0 if it does not exist)."""
        if not self.local:
            try:
                return int(self.fs.du(path, total=True))
            except FileNotFoundError:
                return 0
        total = 0
        for dirpath, _dirs, names in os.walk(path):
            for n in names:
                with contextlib.suppress(OSError):
                    total += os.stat(os.path.join(dirpath, n), follow_symlinks=False).st_size
        return total

    def modified(self, path: str) -> datetime | None:
        """The latest modification time of ``path`` and everything below it (UTC), None if the
        filesystem does not say (then callers must treat the path as new)."""
        if self.local:
            times = []
            for dirpath, _dirs, names in os.walk(path):
                for p in [dirpath, *(os.path.join(dirpath, n) for n in names)]:
                    try:
                        times.append(os.stat(p, follow_symlinks=False).st_mtime)
                    except FileNotFoundError:
                        continue
            return datetime.fromtimestamp(max(times), UTC) if times else None
        try:
            infos = list(self.fs.find(path, detail=True, withdirs=True).values())
        except FileNotFoundError:
            return None
        times = []
        for info in infos:
            t = _info_time(info)
            if t is None and info.get("type") != "directory":
                return None  # a file whose age is unknown: the whole tree counts as new
            if t is not None:
                times.append(t)
        return max(times) if times else None

    def unwritable(self, path: str, deep: bool = True) -> str | None:
        """Local roots: why ``path`` (a file or folder tree to remove or write into) cannot be changed,
        naming the folder; None if it can (or the root is not local, where only trying tells).
        ``deep=False``: only whether something can be created in ``path`` (not every folder inside it)."""
        if not self.local:
            return None
        if os.path.exists(path) and not deep:
            dirs = [path]
        elif os.path.exists(path):  # to remove or rewrite it: its folder, and every folder inside it
            dirs = [os.path.dirname(path), *(d for d, _, _ in os.walk(path))]
        else:  # to create it: its nearest existing ancestor
            p = path
            while not os.path.exists(p) and os.path.dirname(p) != p:
                p = os.path.dirname(p)
            dirs = [p]
        for d in dirs:
            if not os.access(d, os.W_OK | os.X_OK):
                return f"{d}: not writable (Permission denied)"
        return None


def _check_local_root(path: str) -> None:
    """A local artifact root, or its nearest existing ancestor, must be a folder."""
    p = path
    while not os.path.lexists(p) and os.path.dirname(p) != p:
        p = os.path.dirname(p)
    if os.path.exists(p) and not os.path.isdir(p):
        where = "" if p == path else f" (the root {path} would be below it)"
        raise ArtifactError(f"{p}: not a directory{where}; the artifact root must be a folder")


def _info_time(info: Mapping[str, Any]) -> datetime | None:
    """A modification (or creation) time from an fsspec ``info`` dict, as aware UTC."""
    for name in ("mtime", "LastModified", "last_modified", "updated", "created"):
        value = info.get(name)
        if value is None:
            continue
        if isinstance(value, (int, float)):
            return datetime.fromtimestamp(float(value), UTC)
        if isinstance(value, datetime):
            return value if value.tzinfo else value.replace(tzinfo=UTC)
        if isinstance(value, str):
            try:
                t = datetime.fromisoformat(value)  # Python >= 3.11 reads a trailing "Z"
            except ValueError:
                continue
            return t if t.tzinfo else t.replace(tzinfo=UTC)
    return None


def _write_synced(path: str, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _json_default(obj: Any) -> Any:
    # numpy scalars and arrays in summaries become plain numbers / lists.
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "isoformat"):
        return obj.isoformat()
    raise TypeError(f"manifest value of type {type(obj).__name__} is not JSON-serialisable")


def timed() -> _Timer:
    """``with timed() as t: ...; t.seconds`` — wall time of a stage for its manifest."""
    return _Timer()


class _Timer:
    def __enter__(self) -> Self:
        self._t0 = time.perf_counter()
        self.seconds = 0.0
        return self

    def __exit__(self, *exc: object) -> None:
        self.seconds = time.perf_counter() - self._t0
