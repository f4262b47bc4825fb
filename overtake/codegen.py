"""Compile a CasADi solver to a shared library with the machine's C compiler, cached.

The generated C source is hashed together with the compiler command and the CasADi
version; the library is stored under the user cache directory
(``$OVERTAKE_CACHE_DIR``, else ``$XDG_CACHE_HOME/overtake``, else ``~/.cache/overtake``).
Compilation writes to a temporary file and renames it into place, so parallel sweep
workers that compile at the same time never load a half-written library.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from overtake.cache import cache_dir

log = logging.getLogger(__name__)


_MEMORY_SLOTS = 256  # solver instances that may be alive at once in one process


class CompileError(RuntimeError):
    pass


def _compiler() -> str:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    raise CompileError("no C compiler found (set CC, or install gcc)")


class NativeFunction:
    """Calls a compiled CasADi function through ctypes with preallocated buffers.

    Calling the library through ``casadi.external`` converts every argument to a DM and back,
    which costs more than the solve itself for a problem this small; here the inputs are
    copied into fixed numpy buffers whose pointers the C function reads directly.
    """

    def __init__(self, library: Path, fn: ca.Function) -> None:
        self.name = fn.name()
        self._lib = ctypes.CDLL(str(library))
        int_size = getattr(self._lib, f"{library.stem.rsplit('-', 1)[0]}_casadi_int_size")()
        c_int = {4: ctypes.c_int32, 8: ctypes.c_int64}[int_size]
        entry = getattr(self._lib, self.name)
        entry.restype = ctypes.c_int
        self._entry = entry
        getattr(self._lib, f"{self.name}_incref")()
        checkout = getattr(self._lib, f"{self.name}_checkout")
        self._release = getattr(self._lib, f"{self.name}_release")
        self._mem = checkout()
        if self._mem < 0:
            raise CompileError(f"{self.name}: all {_MEMORY_SLOTS} memory slots in use")
        sz = [c_int() for _ in range(4)]
        getattr(self._lib, f"{self.name}_work")(*(ctypes.byref(v) for v in sz))
        sz_arg, sz_res, sz_iw, sz_w = (v.value for v in sz)
        self.names_in = [fn.name_in(i) for i in range(fn.n_in())]
        self.names_out = [fn.name_out(i) for i in range(fn.n_out())]
        for i in range(fn.n_in()):
            if not fn.sparsity_in(i).is_dense():
                raise CompileError(f"{self.name}: input {self.names_in[i]} is not dense")
        self._inputs = [np.zeros(fn.sparsity_in(i).nnz()) for i in range(fn.n_in())]
        self._outputs = [np.zeros(fn.sparsity_out(i).nnz()) for i in range(fn.n_out())]
        ptr = ctypes.POINTER(ctypes.c_double)
        self._arg = (ptr * max(sz_arg, len(self._inputs)))(
            *(a.ctypes.data_as(ptr) for a in self._inputs))
        self._res = (ptr * max(sz_res, len(self._outputs)))(
            *(r.ctypes.data_as(ptr) for r in self._outputs))
        self._iw = (c_int * max(sz_iw, 1))()
        self._w = (ctypes.c_double * max(sz_w, 1))()
        self._index = {n: i for i, n in enumerate(self.names_in)}
        self._named_outputs = tuple(zip(self.names_out, self._outputs))

    def __del__(self) -> None:
        mem = getattr(self, "_mem", -1)
        if mem >= 0:
            self._release(mem)  # the slot (and its solver memory) is reused by the next one
            self._mem = -1

    def __call__(self, **inputs: np.ndarray) -> tuple[int, dict[str, np.ndarray]]:
        """Returns the C function's status flag (0 = ok) and copies of the outputs."""
        buffers, index = self._inputs, self._index
        for name, value in inputs.items():
            buf = buffers[index[name]]
            if type(value) is np.ndarray and value.shape == buf.shape:
                buf[...] = value  # the usual case; np.copyto(np.ravel()) costs 3x more
            else:
                np.copyto(buf, np.ravel(value))
        flag = self._entry(self._arg, self._res, self._iw, self._w, self._mem)
        return int(flag), {n: o.copy() for n, o in self._named_outputs}


def compile_function(fn: ca.Function, name: str, libs: tuple[str, ...]) -> NativeFunction:
    """Generate C for ``fn``, compile it (or reuse the cached build) and load it back."""
    casadi_dir = Path(ca.__file__).parent
    with tempfile.TemporaryDirectory(prefix="overtake-cg-") as tmp:
        src = Path(tmp) / f"{name}.c"
        gen = ca.CodeGenerator(src.name, {"with_header": False, "main": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        code = src.read_bytes()
        # One memory slot per live solver instance (the default is a single slot per
        # process, so a second planner could not check one out).
        flags = ["-O2", "-fPIC", "-shared", f"-DCASADI_MAX_NUM_THREADS={_MEMORY_SLOTS}",
                 f"-I{casadi_dir / 'include'}", f"-L{casadi_dir}", *(f"-l{lib}" for lib in libs),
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
    return NativeFunction(target, fn)
