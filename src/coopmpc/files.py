"""Writing files whole: a crash, an interrupt or a full disk never leaves a broken or a stray file."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

#: Temporary files being written now (removed by a second Ctrl-C before it exits the process).
PENDING: set[str] = set()


def umask() -> int:
    """The process's file-creation mask."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_write(path: str | Path) -> Iterator[IO[bytes]]:
    """A binary file handle whose content replaces ``path`` only once it is written whole.

    The data goes to a hidden temporary file in the same folder, which is given the
    umask's mode (as any other output) and moved over ``path`` with :func:`os.replace`;
    on any error, an interrupt included, it is removed. An :class:`OSError` names the file
    and its folder.
    """
    path = Path(path)
    tmp: str | None = None
    written: str | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale(path)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp")
        PENDING.add(tmp)
        written = tmp
        with os.fdopen(fd, "wb") as fh:
            yield fh
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        raise OSError(e.errno, f"cannot write {path.name} into {path.parent}: {e.strerror or e}") from None
    finally:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        PENDING.discard(written)


def _remove_stale(path: Path) -> None:
    """Remove the temporary files of ``path`` left by writers that no longer run (killed by
    SIGKILL mid-write, which no handler sees); those of live processes are kept."""
    for tmp in path.parent.glob(f".{path.name}.*.tmp"):
        pid = tmp.name[len(path.name) + 2 :].split(".")[0]
        if pid.isdigit() and not _alive(int(pid)):
            tmp.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write a text file whole (see :func:`atomic_write`)."""
    with atomic_write(path) as fh:
        fh.write(text.encode())
