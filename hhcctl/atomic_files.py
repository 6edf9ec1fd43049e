"""Atomic file output and file hashes, shared by every writer in the project.

A reader (another tool, an operator, the rig client) must never see a half-written T
file, proposal, recording, archive, plot or report, and a crash must leave the previous
version in place. Every writer therefore writes to a temporary name in the target's
folder, fsyncs it, renames it over the target and fsyncs the folder.

Temporary files are created with ``open(..., "xb")`` under the process umask, so the
result has the usual permissions (``tempfile.mkstemp`` would make every output private
to its writer).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import secrets
from pathlib import Path

__all__ = ["temp_path_for", "replacing", "write_bytes_atomic", "write_json_atomic",
           "file_sha256", "fsync_dir"]


def temp_path_for(path) -> Path:
    """A unique temporary name beside ``path`` (hidden, ``.part`` suffix)."""
    p = Path(path)
    return p.with_name(f".{p.name}.{os.getpid()}.{secrets.token_hex(4)}.part")


def fsync_dir(folder) -> None:
    """fsync a folder so a rename in it survives a crash (no-op where unsupported)."""
    try:
        fd = os.open(folder if str(folder) else ".", os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - platforms without directory fsync
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def replacing(path, *, fsync: bool = True):
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically.

    Parameters
    ----------
    path : str or Path
        The target.
    fsync : bool
        fsync the file before the rename and the folder after it.

    Yields
    ------
    Path
        Write the new content there (the file need not exist yet).
    """
    target = Path(path)
    tmp = temp_path_for(target)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    if fsync:
        fsync_dir(target.parent)


def write_bytes_atomic(path, data: bytes) -> str:
    """Write ``data`` atomically; return its hex SHA-256."""
    with replacing(path) as tmp:
        with open(tmp, "xb") as fh:
            fh.write(data)
    return hashlib.sha256(data).hexdigest()


def write_json_atomic(path, doc) -> str:
    """Write a JSON document (indented, no NaN) atomically; return the bytes' hex SHA-256."""
    data = (json.dumps(doc, indent=1, allow_nan=False) + "\n").encode()
    return write_bytes_atomic(path, data)


def file_sha256(path) -> str:
    """Hex SHA-256 of a file's content, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
