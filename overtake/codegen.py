"""Compile a CasADi solver to a shared library with the machine's C compiler, cached.

The generated C source is hashed together with the compiler command and the CasADi
version; the library is stored under the user cache directory
(``$OVERTAKE_CACHE_DIR``, else ``$XDG_CACHE_HOME/overtake``, else ``~/.cache/overtake``).
Compilation writes to a temporary file and renames it into place, so parallel sweep
workers that compile at the same time never load a half-written library.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)


class CompileError(RuntimeError):
    pass


def cache_dir() -> Path:
    if os.environ.get("OVERTAKE_CACHE_DIR"):
        return Path(os.environ["OVERTAKE_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "overtake"


def _compiler() -> str:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    raise CompileError("no C compiler found (set CC, or install gcc)")


def compile_function(fn: ca.Function, name: str, libs: tuple[str, ...]) -> ca.Function:
    """Generate C for ``fn``, compile it (or reuse the cached build) and load it back."""
    casadi_dir = Path(ca.__file__).parent
    with tempfile.TemporaryDirectory(prefix="overtake-cg-") as tmp:
        src = Path(tmp) / f"{name}.c"
        gen = ca.CodeGenerator(src.name, {"with_header": False, "main": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        code = src.read_bytes()
        flags = ["-O2", "-fPIC", "-shared", f"-I{casadi_dir / 'include'}",
                 f"-L{casadi_dir}", *(f"-l{lib}" for lib in libs),
                 f"-Wl,-rpath,{casadi_dir}"]
        cc = _compiler()
        key = hashlib.sha256(
            code + " ".join([cc, *flags, ca.__version__]).encode()).hexdigest()[:16]
        target = cache_dir() / f"{name}-{key}.so"
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            partial = target.with_suffix(f".{os.getpid()}.tmp")
            log.info("compiling %s with %s (once; cached at %s)", name, cc, target)
            proc = subprocess.run([cc, str(src), "-o", str(partial), *flags],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                partial.unlink(missing_ok=True)
                last = (proc.stderr.strip().splitlines() or ["unknown error"])[-1]
                raise CompileError(f"{cc} failed: {last}")
            os.replace(partial, target)
    return ca.external(fn.name(), str(target))
