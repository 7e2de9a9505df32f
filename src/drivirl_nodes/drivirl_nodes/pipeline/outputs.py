"""Output directories that appear whole or not at all: a command writes its weights, report or
bag under a temporary sibling name and renames it into place only when it succeeded, so a
Ctrl-C, an error or a full disk never leaves a half-written directory under the real name (and
``--force`` replaces an old one only after the new one is complete)."""
from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import shutil
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

PARTIAL = ".partial-"      # <parent>/.<name>.partial-<pid>: a directory being written


def partial_path(final: str | Path) -> Path:
    """The temporary sibling of ``final`` this process writes into."""
    final = Path(final)
    return final.with_name(f".{final.name}{PARTIAL}{os.getpid()}")


def replaces(final: str | Path) -> str:
    """What a command that rebuilds a derived directory (a report) says of the one it replaces:
    a report is remade from its sources, so the same name replaces it, but never silently.
    "" when nothing (or an empty directory) is there."""
    final = Path(final)
    if not final.exists() or (final.is_dir() and not any(final.iterdir())):
        return ""
    written = datetime.fromtimestamp(final.stat().st_mtime).strftime("%Y-%m-%d %H:%M:%S")
    return f" (replaced the one written {written})"


def replace_dir(tmp: str | Path, final: str | Path) -> Path:
    """Move the finished ``tmp`` to ``final``; an existing ``final`` is swapped with it in one
    step where the kernel can (``renameat2(RENAME_EXCHANGE)``: a reader never finds ``final``
    missing) and deleted only then, else moved aside first and deleted only once ``tmp`` is in
    place (a crash in between leaves both, never neither)."""
    tmp, final = Path(tmp), Path(final)
    old = None
    if final.exists() and _renameat2(tmp, final, _RENAME_EXCHANGE) == 0:
        shutil.rmtree(tmp, ignore_errors=True)          # the old one, now under tmp's name
        return final
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return final


_AT_FDCWD, _RENAME_NOREPLACE, _RENAME_EXCHANGE = -100, 1, 2


def _renameat2(src: Path, dst: Path, flags: int) -> int:
    """Linux ``renameat2``: 0, or the errno (ENOSYS where this libc or kernel lacks it)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        rc = libc.renameat2(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), flags)
    except (AttributeError, OSError):
        return errno.ENOSYS
    return 0 if rc == 0 else ctypes.get_errno()


def rename_new(tmp: str | Path, final: str | Path) -> Path:
    """Move the finished ``tmp`` to ``final`` only if nothing is there: FileExistsError
    otherwise, and ``final`` is left as it was (another run of the same name may have made it
    after our check). Atomic on Linux (``renameat2(RENAME_NOREPLACE)``); elsewhere a check,
    then ``os.rename``, which refuses a non-empty directory."""
    tmp, final = Path(tmp), Path(final)
    err = _renameat2(tmp, final, _RENAME_NOREPLACE)
    if err == 0:
        return final
    if err in (errno.ENOSYS, errno.EINVAL):
        if final.exists():
            raise FileExistsError(errno.EEXIST, "exists", str(final))
        os.rename(tmp, final)
        return final
    raise FileExistsError(err, os.strerror(err), str(final)) if err in (
        errno.EEXIST, errno.ENOTEMPTY) else OSError(err, os.strerror(err), str(final))


@contextlib.contextmanager
def atomic_dir(final: str | Path, keep_existing: bool = False) -> Iterator[Path]:
    """Yield a fresh temporary directory next to ``final``; on success it becomes ``final``
    (``keep_existing``: the non-YAML files of an existing ``final`` are carried over, so a
    ``--force`` over config/weights keeps its README but no stale weights), on any exception
    (KeyboardInterrupt included) it is removed and ``final`` is left as it was."""
    final = Path(final)
    tmp = partial_path(final)
    shutil.rmtree(tmp, ignore_errors=True)
    if keep_existing and final.is_dir():
        shutil.copytree(final, tmp, ignore=shutil.ignore_patterns("*.yaml", "*.yml"),
                        symlinks=True)
    else:
        tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    replace_dir(tmp, final)
