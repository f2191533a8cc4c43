"""Files that survive a crash, and a full or read-only disk that says so.

Every file a run resumes from (checkpoints, potentials, label rounds, the replay's commit, summaries,
credentials) is written by ``write_atomic``: to a temporary file beside it, flushed to the disk
(``fsync``), renamed over the old one, and the folder flushed, so that after a crash, a full disk or a
filesystem remounted read-only the path holds the old file or the new one — never a 0-byte or
half-written one. ``read_checked`` is the other side: a file that is empty or cannot be parsed raises
``UnreadableFile`` naming it, its size and what to do, never an ``EOFError`` traceback.

``disk_problem`` tells a full or read-only disk (ENOSPC, EDQUOT, EROFS) from every other error and
words it with the path and the free space there: services exit with ``EXIT_DISK`` on it (a restart
cannot help) and the launcher stops the run with that line.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, TypeVar

T = TypeVar("T")

DISK_ERRNOS = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded", errno.EROFS: "read-only filesystem"}


MOVE_AWAY = "; move it away to go on without it"     # the way out an UnreadableFile's message ends with


class UnreadableFile(Exception):
    """A file a service resumes from is empty or does not parse (a write cut short by a fault)."""


def fsync_dir(folder: Path) -> None:
    """Flush a folder's entries (a rename into it) to the disk."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: str | Path, data: bytes | str | Callable[[IO[bytes]], None], mode: int | None = None,
                 durable: bool = True) -> None:
    """Replace ``path`` with ``data`` (bytes, text, or a function that writes to a binary file) durably:
    a reader sees the old file or the new one, and after a crash the disk holds one of them whole.
    ``mode``: the new file's permission bits from its creation on (e.g. 0o600 for a secret).
    ``durable=False``: the same replace without the fsyncs (a reader still sees one file whole; a power
    cut may lose the new one) — for files rewritten often whose loss only costs time."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666 if mode is None else mode)
    try:
        if mode is not None:
            os.fchmod(fd, mode)                 # whatever the umask
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)             # a full disk keeps no partial temporary file
        if e.filename is None:                  # torch.save, np.savez: the error names no file
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        fsync_dir(path.parent)


def save_atomic(obj: object, path: Path, previous: Path | None = None) -> None:
    """``torch.save`` through ``write_atomic``: a crash never leaves a half-written checkpoint.
    ``previous``: where the file it replaces is kept (a hard link, a copy where the filesystem has none),
    one earlier good checkpoint for ``read_checked_or_previous`` to fall back to."""
    import torch

    if previous is not None and path.exists() and path.stat().st_size > 0:
        tmp = previous.with_name(f".{previous.name}.tmp")
        tmp.unlink(missing_ok=True)
        try:
            os.link(path, tmp)
        except OSError as e:
            if disk_problem(e, tmp) is not None:
                raise
            shutil.copy2(path, tmp)
        os.replace(tmp, previous)
    write_atomic(path, lambda f: torch.save(obj, f))


def read_checked(path: Path, read: Callable[[Path], T], what: str = "file") -> T:
    """``read(path)``, or ``UnreadableFile`` naming the path, its size and the way out if it is empty or
    does not parse (a missing file is the caller's business: FileNotFoundError passes through)."""
    size = path.stat().st_size
    if size == 0:
        raise UnreadableFile(f"{what} {path} is empty (0 bytes: a write cut short by a full or failed disk?)"
                             + MOVE_AWAY)
    try:
        return read(path)
    except (FileNotFoundError, PermissionError):
        raise
    except Exception as e:  # noqa: BLE001 — torch, numpy and pickle each raise their own kinds
        raise UnreadableFile(f"{what} {path} ({size} bytes) cannot be read: {type(e).__name__}: {e}"
                             + MOVE_AWAY) from None


def read_checked_or_previous(path: Path, previous: Path, read: Callable[[Path], T], what: str = "file",
                             ) -> tuple[T, UnreadableFile | None]:
    """``read_checked(path)``; where that file is empty or does not parse and ``previous`` (the one it replaced,
    kept by ``save_atomic``) reads, that one, with the error that made it the choice (None: ``path`` read).
    Both unreadable: ``path``'s ``UnreadableFile``, saying the previous one failed too."""
    try:
        return read_checked(path, read, what), None
    except UnreadableFile as e:
        if not previous.exists():
            raise
        try:
            return read_checked(previous, read, f"the previous {what}"), e
        except UnreadableFile as e2:
            raise UnreadableFile(f"{str(e).removesuffix(MOVE_AWAY)}, and {e2}") from None


def size_text(n: float) -> str:
    """Bytes as a person reads them: 850 kB, 12.3 MB, 2.16 GB."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}" if n < 100 * scale else f"{n / scale:.0f} {unit}"
    return f"{n / 1e3:.0f} kB"


def free_bytes(path: str | Path) -> int | None:
    """Free bytes on the filesystem holding ``path`` (its nearest existing parent); None if unknown."""
    try:
        return shutil.disk_usage(_nearest_folder(path)).free
    except (OSError, TypeError, ValueError):
        return None


def _nearest_folder(path: str | Path) -> Path:
    """``path`` (a str, bytes — TensorBoard's filenames — or Path) if it is a folder, else its nearest
    existing parent folder."""
    p = Path(os.fsdecode(path)).absolute()
    while not p.is_dir() and p != p.parent:
        p = p.parent
    return p


def read_only(path: str | Path) -> bool:
    """Whether the filesystem holding ``path`` (its nearest existing folder) refuses writes as read-only now.
    Tried, not read off the mount flags: a disk error makes ext4 (errors=remount-ro) read-only while its
    mount still says rw."""
    try:
        p = _nearest_folder(path)
        if os.statvfs(p).f_flag & os.ST_RDONLY:
            return True
        fd, probe = tempfile.mkstemp(prefix=".probe-", dir=p)
    except OSError as e:
        return e.errno == errno.EROFS
    except (TypeError, ValueError):
        return False
    os.close(fd)
    os.unlink(probe)
    return False


def disk_problem(exc: BaseException, where: str | Path | None = None) -> str | None:
    """A full or read-only disk behind ``exc`` (or its causes), in words with the path and the free
    space there (``where``: the path to name when the error carries none); None for any other error."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, OSError) and exc.errno in DISK_ERRNOS:
            where = exc.filename or where or ""
            where = os.fsdecode(where) if isinstance(where, (bytes, os.PathLike)) else str(where)   # TensorBoard: bytes
            free = free_bytes(where) if where and exc.errno != errno.EROFS else None   # read-only: free space is moot
            return (f"{DISK_ERRNOS[exc.errno]}" + (f" writing {where}" if where else "")
                    + (f" ({free / 2**20:.1f} MiB free there)" if free is not None else ""))
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return None
