"""Atomic, checksummed files: a crash never leaves a half-written file in place, and a file that
was damaged after it was written is refused on load with a message that says what to do.

What is atomic
    Every file is written to a hidden temporary file (or folder) beside its target, flushed and
    fsynced, then renamed into place with :func:`os.replace` (the parent folder is fsynced after
    the rename). A reader sees the previous complete file or the new complete file, never a part
    of one. Temporaries left by a killed writer are hidden (``.<name>.*.tmp``), never read, and
    removed by the next write of the same target once they are :data:`STALE_TEMP_SECONDS` old.

Torch files (encoders, prototype banks, policies, training checkpoints)
    :func:`torch.save` writes a zip archive; :func:`atomic_torch_save` puts a SHA-256 in the
    archive's comment (the free-text field at its very end, which torch ignores, of a fixed
    length). The digest covers every byte before the comment (the records, the pickled object,
    every tensor's bytes, the directory and the end record), so a one-byte change anywhere in the
    file is refused (tested on every byte position outside the tensors' data, and on random ones
    inside), and reading it back parses no zip structure. The object is untouched: a plain
    :func:`torch.load` reads the file as before. :func:`verify_torch_file` recomputes the digest
    before anything is unpickled; :func:`load_torch_file` verifies, loads and checks ``format`` /
    ``format_version``.

Files without a checksum
    are refused: every torch file this package reads is one it wrote (a plain
    :func:`torch.save` has no checksum, and version 0.1 has no older files to read).

JSON records (a study cell's ``result.json``)
    :func:`with_json_checksum` adds ``"sha256"``: the SHA-256 of the record's canonical JSON (keys
    sorted, no whitespace) without that entry, so any edit of a value is refused by
    :func:`verify_json_checksum`, while re-indenting the file is not an error.

Skipping verification
    Verification reads each file once (SHA-256: about 0.2 s per 100 MB on one core). Set the
    environment variable ``TORCHRL_CORE_SKIP_VERIFY=1`` to skip it everywhere (format versions
    are still checked), or pass ``verify=False`` where a loader takes it (e.g.
    :class:`~torchrl_core.data.DemoDataset`).
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import tempfile
import time
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import torch
from torchrl import torchrl_logger

from torchrl_core.errors import InputError, InputFileNotFoundError

__all__ = [
    "CHECKSUM_KEY",
    "SKIP_VERIFY_ENV",
    "STALE_TEMP_SECONDS",
    "IntegrityError",
    "atomic_torch_save",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_format",
    "exchange_paths",
    "fsync_dir",
    "load_torch_file",
    "remove_stale_temporaries",
    "sha256_file",
    "verification_enabled",
    "json_checksum",
    "verify_json_checksum",
    "verify_torch_file",
    "with_json_checksum",
]

CHECKSUM_KEY = "torchrl_core_checksum"
_CHECKSUM_SCHEME = 2  # 1: records + directory fields, with the end record parsed
SKIP_VERIFY_ENV = "TORCHRL_CORE_SKIP_VERIFY"
STALE_TEMP_SECONDS = 3600.0
_CHUNK = 8 << 20
_ZIP_MAGIC = b"PK\x03\x04"
_END_RECORD = b"PK\x05\x06"


class IntegrityError(InputError):
    """A file is incomplete, corrupted, or of another format version than this code reads.

    The message names the file, what was expected and what was found, and what to do
    (regenerate, retrain, delete the run folder, ``--overwrite``). A
    :class:`~torchrl_core.errors.InputError`, hence a :class:`ValueError`.

    Examples:
        >>> import os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "state.pt")
        >>> _ = atomic_torch_save({"step": 3}, path)
        >>> data = bytearray(open(path, "rb").read())
        >>> data[100] ^= 0xFF  # one damaged byte
        >>> _ = open(path, "wb").write(bytes(data))
        >>> try:
        ...     load_torch_file(path, what="checkpoint", fix="Delete it.")
        ... except IntegrityError as err:
        ...     print("does not match its checksum" in str(err), str(err).endswith("Delete it."))
        True True
        >>> os.remove(path)
    """


def verification_enabled(verify: bool = True) -> bool:
    """``verify``, unless the environment variable ``TORCHRL_CORE_SKIP_VERIFY`` is set to ``1``.

    Examples:
        >>> verification_enabled(), verification_enabled(False)
        (True, False)
    """
    return verify and os.environ.get(SKIP_VERIFY_ENV, "").strip().lower() not in (
        "1",
        "true",
        "yes",
    )


def sha256_file(path: str | os.PathLike, *, start: int = 0, end: int | None = None) -> str:
    """The hex SHA-256 of the bytes ``[start, end)`` of a file (the whole file by default).

    Examples:
        >>> import os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "x.txt")
        >>> _ = atomic_write_text(path, "abc")
        >>> sha256_file(path)[:16]
        'ba7816bf8f01cfea'
        >>> os.remove(path)
    """
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        _feed(digest, f, start, end)
    return digest.hexdigest()


def _feed(digest: Any, f: Any, start: int, end: int | None) -> None:
    f.seek(start)
    remaining = None if end is None else end - start
    while remaining is None or remaining > 0:
        chunk = f.read(_CHUNK if remaining is None else min(_CHUNK, remaining))
        if not chunk:
            break
        digest.update(chunk)
        if remaining is not None:
            remaining -= len(chunk)


def fsync_dir(path: str | os.PathLike) -> None:
    """Flushes a folder's entries (a rename into it) to disk; a no-op where folders cannot be
    opened (Windows).

    Examples:
        >>> import tempfile
        >>> fsync_dir(tempfile.gettempdir())
    """
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def remove_stale_temporaries(
    parent: str | os.PathLike, pattern: str, max_age: float | None = None
) -> list[Path]:
    """Removes the temporaries matching ``pattern`` in ``parent`` older than ``max_age`` seconds.

    Killed writers leave hidden temporaries (files or folders) beside their target. A fresh one
    may belong to a writer that is still running, so only those untouched for ``max_age``
    (default :data:`STALE_TEMP_SECONDS`) are removed.

    Returns:
        The paths removed.

    Examples:
        >>> import os, tempfile
        >>> folder = tempfile.mkdtemp()
        >>> old = os.path.join(folder, ".x.pt.abc.tmp")
        >>> _ = open(old, "w").write("partial")
        >>> os.utime(old, (0, 0))  # untouched since 1970
        >>> [p.name for p in remove_stale_temporaries(folder, ".x.pt.*.tmp")]
        ['.x.pt.abc.tmp']
        >>> os.rmdir(folder)
    """
    import shutil

    max_age = STALE_TEMP_SECONDS if max_age is None else max_age
    removed = []
    now = time.time()
    for candidate in Path(parent).glob(pattern):
        try:
            if now - candidate.lstat().st_mtime < max_age:
                continue
            if candidate.is_dir() and not candidate.is_symlink():
                shutil.rmtree(candidate)
            else:
                candidate.unlink()
        except OSError:
            continue  # another process removed it, or we may not: leave it
        removed.append(candidate)
        torchrl_logger.info(f"Removed {candidate}, left by an interrupted write")
    return removed


# -- torch files --------------------------------------------------------------------------------


def _trailer(digest: str) -> bytes:
    """The archive comment that carries the checksum: a fixed length, whatever the digest."""
    record = {"algorithm": "sha256", "scheme": _CHECKSUM_SCHEME, "digest": digest}
    return json.dumps({CHECKSUM_KEY: record}).encode()


_TRAILER_LEN = len(_trailer("0" * 64))


def _set_comment(f: Any, comment: bytes) -> None:
    f.seek(0)
    with zipfile.ZipFile(f, mode="a") as archive:
        archive.comment = comment  # rewrites the directory (as zipfile writes it) and end record


def _append_checksum(f: Any) -> None:
    """Puts the checksum in the comment of the torch archive open (read + write) in ``f``: a
    placeholder of the final length first (zipfile writes the end record, comment length
    included, once), then the SHA-256 of every byte before the comment over the placeholder."""
    f.flush()
    _set_comment(f, _trailer("0" * 64))
    size = f.seek(0, os.SEEK_END)
    digest = hashlib.sha256()
    _feed(digest, f, 0, size - _TRAILER_LEN)
    f.seek(size - _TRAILER_LEN)
    f.write(_trailer(digest.hexdigest()))


def atomic_torch_save(obj: Any, path: str | os.PathLike, *, checksum: bool = True) -> Path:
    """``torch.save`` to a temporary file beside ``path``, add a checksum, fsync, rename into place.

    Args:
        obj: what :func:`torch.save` accepts.
        path: the destination; parent folders are created.

    Keyword Args:
        checksum: put the checksum (see the module doc) that :func:`load_torch_file` verifies in
            the archive's comment; a plain :func:`torch.load` ignores it.

    Returns:
        ``path``.

    Examples:
        >>> import os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "run", "checkpoint.pt")
        >>> _ = atomic_torch_save({"step": 7, "w": torch.ones(3)}, path)
        >>> torch.load(path, weights_only=True)["step"]  # a plain torch file
        7
        >>> verify_torch_file(path)
        True
        >>> os.listdir(os.path.dirname(path))  # no temporary left behind
        ['checkpoint.pt']
    """

    def write(f: BinaryIO) -> None:
        torch.save(obj, f)
        if checksum:
            _append_checksum(f)

    return atomic_write(path, write)


def _problem(path: Path, what: str, problem: str, fix: str) -> IntegrityError:
    return IntegrityError(f"{what} {str(path)!r} {problem}. {fix}".rstrip())


def verify_torch_file(
    path: str | os.PathLike, *, what: str = "torch file", fix: str = "", verify: bool = True
) -> bool:
    """Checks a torch file against the checksum :func:`atomic_torch_save` stored in it.

    Args:
        path: the file.
        what: how to name it in messages (``"policy file"``, ``"Stage III checkpoint"``).
        fix: what the user should do about a bad file, appended to the error message.
        verify: ``False`` (or ``TORCHRL_CORE_SKIP_VERIFY=1``) skips the check.

    Returns:
        ``True`` when the checksum matches; ``False`` when verification is off.

    Raises:
        FileNotFoundError: no file at ``path``.
        IntegrityError: the file carries no checksum (a plain :func:`torch.save`, or not a torch
            file at all), is truncated (e.g. left by a killed writer) or its bytes do not match
            its checksum.

    Examples:
        >>> import os, tempfile
        >>> folder = tempfile.mkdtemp()
        >>> path = atomic_torch_save({"w": torch.arange(1000)}, os.path.join(folder, "w.pt"))
        >>> verify_torch_file(path)
        True
        >>> half = os.path.join(folder, "half.pt")  # what a writer killed halfway leaves
        >>> _ = open(half, "wb").write(open(path, "rb").read()[:3000])
        >>> verify_torch_file(half, fix="Write it again.")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_core._io.IntegrityError: torch file '...half.pt' is incomplete or corrupt ...
        >>> torch.save({"w": 1}, path)  # a plain torch.save: no checksum
        >>> verify_torch_file(path)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_core._io.IntegrityError: torch file '...w.pt' carries no checksum: ...
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileNotFoundError(f"no {what} at {str(path)!r}.")
    if not verification_enabled(verify):
        return False
    unsigned = (
        "carries no checksum: it was not written by torchrl_core (a plain torch.save, another "
        "program) or its end was damaged"
    )
    with open(path, "rb") as f:
        magic = f.read(4)
        size = f.seek(0, os.SEEK_END)
        f.seek(max(0, size - _TRAILER_LEN))
        tail = f.read()
        try:
            record = json.loads(tail)[CHECKSUM_KEY]
            expected = str(record["digest"])
            algorithm, scheme = record.get("algorithm"), record.get("scheme")
        except Exception as err:  # no checksum comment (torch.save writes none), or a damaged one
            if magic != _ZIP_MAGIC or tail[-22:-18] == _END_RECORD:
                # not a zip archive, or one that ends with an end record and no comment
                raise _problem(path, what, unsigned, fix) from err
            if b'"scheme": 1' in tail:  # the comment of checksum scheme 1 is longer
                raise _problem(
                    path,
                    what,
                    "has a checksum of another kind (scheme 1, written by an earlier torchrl_core; "
                    f"this one reads scheme {_CHECKSUM_SCHEME})",
                    fix,
                ) from err
            if CHECKSUM_KEY.encode()[:8] in tail:
                raise _problem(
                    path, what, f"is corrupt: its checksum cannot be read ({err!r})", fix
                ) from err
            raise _problem(
                path,
                what,
                "is incomplete or corrupt (its end is missing: a writer killed mid-write leaves "
                "such a file, but never under the target's name; a copy cut short, too)",
                fix,
            ) from err
        if algorithm != "sha256" or scheme != _CHECKSUM_SCHEME:
            raise _problem(
                path,
                what,
                f"has a checksum of another kind ({algorithm!r}, scheme {scheme!r}; this "
                f"torchrl_core reads sha256 scheme {_CHECKSUM_SCHEME}): it was written by another "
                "torchrl_core",
                fix,
            )
        digest = hashlib.sha256()
        _feed(digest, f, 0, size - _TRAILER_LEN)
        actual = digest.hexdigest()
    if actual != expected:
        raise _problem(
            path,
            what,
            f"does not match its checksum (sha256 {actual[:16]}..., expected {expected[:16]}...): "
            "it was damaged after it was written (disk error, partial copy, edit)",
            fix,
        )
    return True


def check_format(
    payload: Any,
    path: str | os.PathLike,
    *,
    format: str,
    version: int,
    what: str,
    fix: str = "",
) -> None:
    """Refuses a loaded file whose ``"format"`` / ``"format_version"`` are not the expected ones.

    Args:
        payload: the loaded object (a dict with ``"format"`` and ``"format_version"``).
        path: the file, for messages.
        format: the expected format name.
        version: the version this code reads.
        what: how to name the file in messages.
        fix: what to do about a refused file, appended to the message.

    Raises:
        IntegrityError: another format, or another version.

    Examples:
        >>> check_format({"format": "a", "format_version": 1}, "f.pt", format="a", version=1,
        ...              what="file")
        >>> check_format({"format": "a", "format_version": 2}, "f.pt", format="a", version=1,
        ...              what="file", fix="Regenerate it.")
        Traceback (most recent call last):
        ...
        torchrl_core._io.IntegrityError: file 'f.pt' has format_version 2; this torchrl_core reads version 1 only. Regenerate it.
    """
    path = Path(path)
    found = payload.get("format") if isinstance(payload, Mapping) else type(payload).__name__
    if found != format:
        raise _problem(path, what, f"has format {found!r}, expected {format!r}", fix)
    found_version = payload.get("format_version")
    if found_version != version:
        raise _problem(
            path,
            what,
            f"has format_version {found_version!r}; this torchrl_core reads version {version} only",
            fix,
        )


def load_torch_file(
    path: str | os.PathLike,
    *,
    what: str = "torch file",
    fix: str = "",
    format: str | None = None,
    version: int | None = None,
    map_location: Any = "cpu",
    weights_only: bool = True,
    verify: bool = True,
) -> Any:
    """Verifies a torch file's checksum, loads it and checks its format and version.

    Args:
        path: the file.

    Keyword Args:
        what, fix: how to name the file and what to do about a bad one, in messages.
        format, version: as in :func:`check_format` (not checked when ``format`` is ``None``).
        map_location, weights_only: as in :func:`torch.load`.
        verify: check the checksum (see :func:`verification_enabled`).

    Raises:
        FileNotFoundError: no file at ``path``.
        IntegrityError: incomplete, corrupt, unreadable by :func:`torch.load`, or of another
            format or version.

    Examples:
        >>> import os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "ckpt.pt")
        >>> _ = atomic_torch_save({"format": "demo", "format_version": 1, "step": 5}, path)
        >>> load_torch_file(path, format="demo", version=1)["step"]
        5
        >>> load_torch_file(path, what="checkpoint", format="demo", version=2,
        ...                 fix="Delete the run folder.")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_core._io.IntegrityError: checkpoint '...ckpt.pt' has format_version 1; this torchrl_core reads version 2 only. Delete the run folder.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileNotFoundError(f"no {what} at {str(path)!r}.")
    verify_torch_file(path, what=what, fix=fix, verify=verify)  # before anything is unpickled
    try:
        payload = torch.load(path, map_location=map_location, weights_only=weights_only)
    except Exception as err:  # garbage raises UnpicklingError, EOFError, RuntimeError, KeyError...
        raise _problem(
            path, what, f"is not a readable torch file ({type(err).__name__}: {err})", fix
        ) from err
    if format is not None:
        check_format(
            payload,
            path,
            format=format,
            version=version,
            what=what,
            fix=fix,
        )
    return payload


# -- text ---------------------------------------------------------------------------------------


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Writes ``text`` (UTF-8) to a temporary file beside ``path``, fsyncs it, renames it into place.

    Examples:
        >>> import os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "result.json")
        >>> _ = atomic_write_text(path, '{"ok": true}')
        >>> open(path).read()
        '{"ok": true}'
    """
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Writes ``data`` to ``path`` atomically (:func:`atomic_write`)."""
    return atomic_write(path, lambda f: f.write(data))


def _file_mode(path: Path) -> int:
    """The permission bits for ``path``: those of the file it replaces, else 0666 less the umask."""
    try:
        return path.stat().st_mode & 0o777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], Any]) -> Path:
    """The one atomic writer of the package: ``write(f)`` fills a temporary file beside
    ``path`` (opened ``w+b``, so a writer may read back what it wrote), which is fsynced and
    renamed into place with :func:`os.replace`; the folder is fsynced after. A reader sees the
    old file or the new one, never half of one; a failed ``write`` leaves no temporary behind.

    Examples:
        >>> import os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "out", "data.bin")
        >>> _ = atomic_write(path, lambda f: f.write(b"abc"))
        >>> open(path, "rb").read(), os.listdir(os.path.dirname(path))
        (b'abc', ['data.bin'])
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, f".{path.name}.*.tmp")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w+b") as f:
            write(f)
            # mkstemp creates the file 0600: give it the mode a plain open() would (or the
            # replaced file's), so that written results stay readable by the group
            os.fchmod(f.fileno(), _file_mode(path))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def json_checksum(record: Mapping[str, Any]) -> str:
    """The SHA-256 of ``record``'s canonical JSON (sorted keys, compact), its ``"sha256"`` left out.

    Examples:
        >>> json_checksum({"b": 1, "a": [1.5]}) == json_checksum({"a": [1.5], "b": 1, "sha256": "x"})
        True
    """
    body = {k: v for k, v in record.items() if k != "sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def with_json_checksum(record: Mapping[str, Any]) -> dict[str, Any]:
    """``record`` with its ``"sha256"`` (see :func:`json_checksum`), ready for :func:`json.dumps`.

    Examples:
        >>> record = with_json_checksum({"cells": [], "seconds": {}})
        >>> verify_json_checksum(record, "result.json", what="study result")
        True
    """
    return {**record, "sha256": json_checksum(record)}


def verify_json_checksum(
    record: Mapping[str, Any], path: str | os.PathLike, *, what: str, fix: str = ""
) -> bool:
    """Checks a loaded JSON record's ``"sha256"``.

    Returns:
        ``True`` when verified; ``False`` when verification is off (``TORCHRL_CORE_SKIP_VERIFY=1``).

    Raises:
        IntegrityError: the record carries no checksum, or was changed after it was written.

    Examples:
        >>> record = with_json_checksum({"successes": 3})
        >>> record["successes"] = 30
        >>> verify_json_checksum(record, "result.json", what="study result", fix="Delete it.")
        Traceback (most recent call last):
        ...
        torchrl_core._io.IntegrityError: study result 'result.json' fails its checksum (it was changed or damaged after it was written). Delete it.
    """
    path = Path(path)
    if "sha256" not in record:
        raise _problem(path, what, "carries no checksum: it was not written by torchrl_core", fix)
    if not verification_enabled():
        return False
    if record["sha256"] != json_checksum(record):
        raise _problem(
            path, what, "fails its checksum (it was changed or damaged after it was written)", fix
        )
    return True


# -- folders ------------------------------------------------------------------------------------

_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100


def exchange_paths(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Atomically swaps two existing paths (Linux ``renameat2(RENAME_EXCHANGE)``).

    Returns:
        ``True`` when swapped; ``False`` where the system or the file system cannot (the caller
        then falls back to two renames).

    Examples:
        >>> import os, tempfile
        >>> folder = tempfile.mkdtemp()
        >>> for name in ("a", "b"):
        ...     os.mkdir(os.path.join(folder, name))
        ...     _ = open(os.path.join(folder, name, name), "w").write(name)
        >>> swapped = exchange_paths(os.path.join(folder, "a"), os.path.join(folder, "b"))
        >>> not swapped or os.listdir(os.path.join(folder, "a")) == ["b"]
        True
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_uint,
    ]
    renameat2.restype = ctypes.c_int
    result = renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    return result == 0
