"""Compile a CasADi solver to a shared library with the machine's C compiler, cached.

The library is stored under the user cache directory (``overtake.cache``), named by a hash
of what defines the problem (the caller's key material: its parameters and the source of the
modules that build it), the compiler command, the CasADi version and this module's source.
A cache hit loads the library without building the CasADi function at all (generating the
code only to hash it cost ~0.1 s in every process, and every sweep run is one); the library
describes its own inputs and outputs. Compilation writes to a temporary file and
renames it into place, so parallel sweep workers that compile at the same time never load a
half-written library.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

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

    def __init__(self, library: Path, entry: str) -> None:
        self.name = entry
        self._lib = ctypes.CDLL(str(library))
        int_size = getattr(self._lib, f"{library.stem.rsplit('-', 1)[0]}_casadi_int_size")()
        c_int = {4: ctypes.c_int32, 8: ctypes.c_int64}[int_size]
        fn = self._symbols(entry, c_int)
        self._entry = fn["entry"]
        fn["incref"]()
        self._release = fn["release"]
        self._mem = fn["checkout"]()
        if self._mem < 0:
            raise CompileError(f"{entry}: all {_MEMORY_SLOTS} memory slots in use")
        sz = [c_int() for _ in range(4)]
        fn["work"](*(ctypes.byref(v) for v in sz))
        sz_arg, sz_res, sz_iw, sz_w = (v.value for v in sz)
        self.names_in = [fn["name_in"](i).decode() for i in range(fn["n_in"]())]
        self.names_out = [fn["name_out"](i).decode() for i in range(fn["n_out"]())]
        self._inputs = [np.zeros(self._dense_size(fn["sparsity_in"](i), n))
                        for i, n in enumerate(self.names_in)]
        self._outputs = [np.zeros(self._dense_size(fn["sparsity_out"](i), n))
                         for i, n in enumerate(self.names_out)]
        ptr = ctypes.POINTER(ctypes.c_double)
        self._arg = (ptr * max(sz_arg, len(self._inputs)))(
            *(a.ctypes.data_as(ptr) for a in self._inputs))
        self._res = (ptr * max(sz_res, len(self._outputs)))(
            *(r.ctypes.data_as(ptr) for r in self._outputs))
        self._iw = (c_int * max(sz_iw, 1))()
        self._w = (ctypes.c_double * max(sz_w, 1))()
        self._index = {n: i for i, n in enumerate(self.names_in)}
        self._named_outputs = tuple(zip(self.names_out, self._outputs))
        self._output_of = dict(self._named_outputs)

    def _symbols(self, entry: str, c_int: type) -> dict[str, Any]:
        """The C API CasADi generates for a function ``entry``, with its types."""
        lib = self._lib
        int_ptr: Any = ctypes.POINTER(c_int)  # c_int is chosen at run time (int32 or int64)
        spec: dict[str, tuple[str, Any, list]] = {
            "entry": (entry, ctypes.c_int, []),
            "incref": (f"{entry}_incref", None, []),
            "checkout": (f"{entry}_checkout", ctypes.c_int, []),
            "release": (f"{entry}_release", None, [ctypes.c_int]),
            "work": (f"{entry}_work", ctypes.c_int, [int_ptr] * 4),
            "n_in": (f"{entry}_n_in", c_int, []),
            "n_out": (f"{entry}_n_out", c_int, []),
            "name_in": (f"{entry}_name_in", ctypes.c_char_p, [c_int]),
            "name_out": (f"{entry}_name_out", ctypes.c_char_p, [c_int]),
            "sparsity_in": (f"{entry}_sparsity_in", int_ptr, [c_int]),
            "sparsity_out": (f"{entry}_sparsity_out", int_ptr, [c_int]),
        }
        out = {}
        for key, (symbol, restype, argtypes) in spec.items():
            f = getattr(lib, symbol)
            f.restype = restype
            if argtypes:
                f.argtypes = argtypes
            out[key] = f
        return out

    def _dense_size(self, sparsity: Any, what: str) -> int:
        """Entries of a dense argument; CasADi's compressed pattern is (rows, cols, 1)."""
        rows, cols, dense = sparsity[0], sparsity[1], sparsity[2]
        if dense != 1 and rows * cols > 0:
            raise CompileError(f"{self.name}: {what} is not dense")
        return int(rows * cols)

    def __del__(self) -> None:
        mem = getattr(self, "_mem", -1)
        if mem >= 0:
            self._release(mem)  # the slot (and its solver memory) is reused by the next one
            self._mem = -1

    def input(self, name: str) -> np.ndarray:
        """The buffer the C function reads input ``name`` from: filling it in place and then
        calling ``run`` saves ``__call__``'s copies (the function never writes its inputs)."""
        return self._inputs[self._index[name]]

    def output(self, name: str) -> np.ndarray:
        """The buffer ``run`` writes output ``name`` to (overwritten by the next call)."""
        return self._output_of[name]

    def run(self) -> int:
        """Call the C function on its buffers as they are; its status flag (0 = ok)."""
        return int(self._entry(self._arg, self._res, self._iw, self._w, self._mem))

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


def load_or_compile(name: str, entry: str, key_material: bytes,
                    build: Callable[[], ca.Function], libs: tuple[str, ...]) -> NativeFunction:
    """The cached library for ``key_material``, or ``build()``'s function generated as C,
    compiled and cached. ``entry`` is the name of the function ``build`` returns."""
    casadi_dir = Path(ca.__file__).parent
    # One memory slot per live solver instance (the default is a single slot per process, so
    # a second planner could not check one out).
    flags = ["-O2", "-fPIC", "-shared", f"-DCASADI_MAX_NUM_THREADS={_MEMORY_SLOTS}",
             f"-I{casadi_dir / 'include'}", f"-L{casadi_dir}", *(f"-l{lib}" for lib in libs),
             f"-Wl,-rpath,{casadi_dir}"]
    cc = _compiler()
    key = hashlib.sha256(
        key_material + Path(__file__).read_bytes()
        # casadi's stubs omit __version__, which the module has
        + " ".join([cc, *flags, ca.__version__]).encode()  # type: ignore[attr-defined]
    ).hexdigest()[:16]
    target = cache_dir() / f"{name}-{key}.so"
    if not target.exists():
        fn = build()
        if fn.name() != entry:
            raise CompileError(f"{name}: built function is {fn.name()!r}, not {entry!r}")
        with tempfile.TemporaryDirectory(prefix="overtake-cg-") as tmp:
            src = Path(tmp) / f"{name}.c"
            gen = ca.CodeGenerator(src.name, {"with_header": False, "main": False})
            gen.add(fn)
            gen.generate(tmp + os.sep)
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
    return NativeFunction(target, entry)
