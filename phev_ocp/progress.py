"""Progress reporting on stderr; ``--quiet`` silences it (``set_quiet(True)``)."""
from __future__ import annotations

import os
import sys
from contextlib import contextmanager

from tqdm import tqdm

_QUIET = False


def set_quiet(quiet: bool) -> None:
    global _QUIET
    _QUIET = bool(quiet)


def is_quiet() -> bool:
    return _QUIET


def progress(iterable=None, total=None, desc: str = "", **kw):
    """A tqdm bar on stderr, disabled when quiet."""
    return tqdm(iterable, total=total, desc=desc, file=sys.stderr, disable=_QUIET, leave=False,
                dynamic_ncols=True, **kw)


def note(msg: str) -> None:
    """A one-line notice on stderr (also silenced by --quiet)."""
    if not _QUIET:
        print(msg, file=sys.stderr)


@contextmanager
def native_output_to_stderr():
    """Route what compiled solvers print at the C level (Bonmin and Cbc log every node NLP on
    stdout whatever their log-level options say) to stderr, or drop it when quiet, so that
    stdout stays for results."""
    from wurlitzer import pipes

    if _QUIET:
        with open(os.devnull, "w") as sink, pipes(stdout=sink, stderr=sink):
            yield
    else:
        with pipes(stdout=sys.stderr, stderr=sys.stderr):
            yield
