"""Output files and folders that are never seen half-written.

* :func:`atomic_write` / :func:`atomic_write_text`: one file, written to a temporary name in the
  same folder and renamed into place.
* :func:`check_output_dir`: is a path usable as an output folder?  Asked before any work.
* :func:`staged_dir`: a run's folder as one unit.  Everything is written into a temporary
  sibling folder; only when the block finishes does it replace the target folder as a whole.
  Interrupted (Ctrl-C, an exception), the target keeps the previous complete run, or nothing.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

from .errors import InputError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, write: Callable[[str], object]) -> Path:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then rename it into place.

    An interrupted or failing write leaves no partial output behind.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name + ".", suffix=path.suffix or ".tmp")
    os.close(fd)
    try:
        write(tmp)
        # mkstemp makes the file private (0600); the result should be as readable as any file
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to a temporary file beside ``path`` and rename it into place."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def check_output_dir(path: str | Path, source: str = "--out") -> Path:
    """Raise :class:`InputError` unless ``path`` can become (or already is) an output folder.

    Checked before any work: an existing file, a path below a file, or a parent folder that
    cannot be written are refused with one line that names the path.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InputError(source, source, str(path), "a folder (this path is an existing file)")
    parent = p.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(source, source, str(path), f"a folder path ({parent} is a file)")
    # the folder is written as a sibling and renamed (staged_dir), so its parent must take a new
    # folder: try it (permissions alone do not tell, e.g. /proc for root)
    probe_in = p.absolute().parent if p.absolute().parent.exists() else parent
    try:
        os.rmdir(tempfile.mkdtemp(dir=probe_in, prefix=".phev_ocp_probe."))
    except OSError as exc:
        raise InputError(source, source, str(path),
                         f"a folder this user can create ({probe_in}: {exc.strerror})") from None
    return p


@contextmanager
def staged_dir(target: str | Path) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``target``; on success it replaces ``target`` whole.

    The previous content of ``target`` is removed only after the new folder is complete.  On
    any exception (including ``KeyboardInterrupt``) the temporary folder is deleted and
    ``target`` is left as it was.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix="." + target.name + ".new."))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        old = None
        if target.exists():
            old = Path(tempfile.mkdtemp(dir=target.parent, prefix="." + target.name + ".old."))
            os.rmdir(old)
            os.replace(target, old)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
