"""Compile generated C once and cache it: the shared machinery of every consumer that needs the
model's Functions (or their derivatives) at C speed.

CasADi generates the C; this module only compiles it, keyed by a hash of the source, the flags,
the machine and the CasADi version, so a changed model never loads a stale library.  Libraries
are written under a temporary name and renamed, so concurrent processes never load a partial
file.
"""
from __future__ import annotations

import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Sequence

import casadi as ca


def cache_dir(sub: str) -> Path:
    """Folder for compiled libraries of one consumer (``$PHEV_OCP_CACHE/<sub>`` or the user cache).

    Parameters
    ----------
    sub : str
        Consumer name, e.g. ``"dp"`` or ``"nlp"``.
    """
    env = os.environ.get("PHEV_OCP_CACHE")
    if env:
        return Path(env) / sub
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "phev_ocp" / sub


def compiler() -> str | None:
    """The C compiler (``$CC``, gcc or cc), or None."""
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


def compile_source(src: str, stem: str, sub: str, flag_sets: Sequence[Sequence[str]]) -> Path | None:
    """Compile C source ``src`` into a shared library (cached by a hash of everything that matters).

    Parameters
    ----------
    src : str
        The C source.
    stem : str
        File-name stem of the library.
    sub : str
        Cache sub-folder (see :func:`cache_dir`).
    flag_sets : sequence of flag lists
        Tried in order (e.g. with and without OpenMP); ``-fPIC -shared`` are added.

    Returns
    -------
    pathlib.Path or None
        The library, or None when no compiler is available or every flag set failed.
    """
    cc = compiler()
    if cc is None:
        return None
    key = hashlib.sha256((src + repr(list(map(list, flag_sets))) + platform.machine()
                          + ca.__version__).encode()).hexdigest()[:20]
    try:
        out_dir = cache_dir(sub)
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError:
        out_dir = Path(tempfile.gettempdir()) / f"phev_ocp_{sub}_cache"
        out_dir.mkdir(parents=True, exist_ok=True)
    lib = out_dir / f"{stem}_{key}.so"
    if lib.is_file():
        return lib
    csrc = out_dir / f".{stem}_{key}_{os.getpid()}.c"
    tmp_lib = out_dir / f".{stem}_{key}_{os.getpid()}.so"
    csrc.write_text(src)
    try:
        for flags in flag_sets:
            proc = subprocess.run([cc, *flags, "-fPIC", "-shared", str(csrc), "-o", str(tmp_lib), "-lm"],
                                  capture_output=True)
            if proc.returncode == 0:
                os.replace(tmp_lib, lib)
                return lib
        return None
    finally:
        for f in (csrc, tmp_lib):
            if f.exists():
                f.unlink()


def generate_source(funs: Sequence[ca.Function], name: str) -> str:
    """C source of ``funs`` (with CasADi's external-function API), as one translation unit."""
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for f in funs:
            cg.add(f)
        cg.generate(tmp + os.sep)
        return Path(tmp, f"{name}.c").read_text()


def compiled_functions(funs: Sequence[ca.Function], name: str, sub: str,
                       flags: Sequence[str] = ("-O2",)) -> dict[str, ca.Function] | None:
    """``funs`` compiled to C and loaded back as CasADi externals, keyed by function name.

    Returns None when there is no working compiler; callers then use ``funs`` as they are (the
    same expressions, in CasADi's virtual machine).
    """
    lib = compile_source(generate_source(funs, name), name, sub, [list(flags)])
    if lib is None:
        return None
    return {f.name(): ca.external(f.name(), str(lib)) for f in funs}
