"""Output folders that never write through a planted symbolic link.

:func:`prepare_output_dir` checks an output folder *before* any work is done: it must be a
directory (or not exist yet), must hold no symbolic link anywhere inside (a link planted in an
output folder could redirect a write to any file the user can write), and must be writable.
:func:`write_bytes` then writes each file through a temporary file in the same folder and an
atomic rename, so even a link planted later is replaced, never followed.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from geocond_core.errors import InputError

__all__ = ["OutputDirError", "prepare_output_dir", "write_bytes", "write_text"]

_UMASK = os.umask(0o022)
os.umask(_UMASK)


class OutputDirError(InputError):
    """An output folder that cannot be used safely (a link inside, not a folder, not writable)."""


def _links_inside(root: Path, max_entries: int = 100_000) -> Path | None:
    """The first symbolic link found under ``root`` (not following links), or ``None``."""
    seen = 0
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            if p.is_symlink():
                return p
            seen += 1
            if seen >= max_entries:
                return None
    return None


def prepare_output_dir(path: str | os.PathLike[str], what: str = "output folder") -> bool:
    """Check (and create) an output folder; returns whether it was created by this call.

    Raises :class:`OutputDirError` when ``path`` exists and is not a directory, is itself a
    symbolic link, holds a symbolic link anywhere inside, or is not writable. Call it before
    the work whose results go there, so a bad folder costs nothing.
    """
    root = Path(path)
    if root.is_symlink():
        raise OutputDirError(f"{what} {root}: is a symbolic link (refusing to write through it; give its target)")
    if root.exists() and not root.is_dir():
        raise OutputDirError(f"{what} {root}: exists and is not a folder")
    created = not root.exists()
    if not created:
        link = _links_inside(root)
        if link is not None:
            raise OutputDirError(f"{what} {root}: holds a symbolic link {link} (refusing to write through it; "
                                 "remove it or choose another folder)")
    try:
        root.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".geocond-write-test-", dir=root)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputDirError(f"{what} {root}: not writable ({exc.strerror or exc})") from None
    return created


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary file in its folder and ``os.replace``.

    The rename replaces a symbolic link at ``path`` instead of following it; the folder itself
    must not be a link (:func:`prepare_output_dir` checked that)."""
    path = Path(path)
    if path.parent.is_symlink():
        raise OutputDirError(f"{path.parent}: is a symbolic link (refusing to write through it)")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.lexists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """:func:`write_bytes` of ``text`` encoded as UTF-8."""
    return write_bytes(path, text.encode("utf-8"))
