"""Calling CasADi functions on the hot path without allocation.

:class:`FastFunction` binds preallocated numpy arrays to a CasADi
``Function.buffer()``; one call then costs well under a microsecond plus the
function's own arithmetic, instead of tens of microseconds of numpy<->DM
conversion.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray


class FastFunction:
    """A CasADi function with bound input and output buffers.

    Inputs are written into :attr:`args` (column-major for matrices), then
    :meth:`__call__` evaluates in place into :attr:`res`.

    Args:
        fun: The CasADi function (SX or MX, dense inputs and outputs).
    """

    def __init__(self, fun: ca.Function) -> None:
        self.fun = fun
        self.args: list[NDArray[np.float64]] = [
            np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())
        ]
        self.res: list[NDArray[np.float64]] = [
            np.zeros(fun.nnz_out(i)) for i in range(fun.n_out())
        ]
        self._buf, self._eval = fun.buffer()
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))  # type: ignore[call-arg,arg-type]
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))  # type: ignore[call-arg,arg-type]

    def __call__(self, *inputs: Any) -> list[NDArray[np.float64]]:
        """Evaluate; each given input is copied into its buffer first.

        Args:
            *inputs: Optional new values for the inputs, in order; pass none
                to evaluate on what is already in :attr:`args`.

        Returns:
            The output buffers (reused on every call: copy to keep).
        """
        for a, x in zip(self.args, inputs, strict=False):
            a[:] = np.ravel(x, order="F")
        self._eval()
        return self.res

    def out(self, i: int, shape: tuple[int, ...] | None = None) -> NDArray[np.float64]:
        """Output ``i`` as a view reshaped column-major to ``shape``."""
        r = self.res[i]
        return r if shape is None else r.reshape(shape, order="F")


def cache_dir() -> Path:
    """Where compiled CasADi code is cached (``$TDCR_CACHE_DIR`` or ~/.cache/tdcr/casadi)."""
    env = os.environ.get("TDCR_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "tdcr" / "casadi"


def compile_native(fun: ca.Function, flags: Sequence[str] = ("-O2",)) -> tuple[ca.Function, str]:
    """The same function as CasADi-generated C, compiled once and cached by source hash.

    The C source is generated from ``fun`` and compiled with the system C
    compiler into a shared library named after a hash of the source and the
    flags, then loaded with ``casadi.external``. Concurrent builders are safe
    (atomic rename). Without a compiler, when the build fails, or with
    ``TDCR_NO_NATIVE=1``, ``fun`` itself is returned.

    Args:
        fun: An SX function with dense inputs and outputs.
        flags: Optimisation flags for the compiler.

    Returns:
        (function, backend): the compiled function and ``"c"``, or ``fun`` and
        ``"vm (<why>)"``.
    """
    if os.environ.get("TDCR_NO_NATIVE") == "1":
        return fun, "vm (TDCR_NO_NATIVE=1)"
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None:
        return fun, "vm (no C compiler)"
    name = fun.name()
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    gen.add(fun)
    src = gen.dump()
    all_flags = [*flags, "-shared", "-fPIC"]
    digest = hashlib.sha256((src + " ".join([cc, *all_flags])).encode()).hexdigest()[:20]
    folder = cache_dir()
    lib = folder / f"{name}_{digest}.so"
    try:
        if not lib.exists():
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=folder) as tmp:
                c_file = Path(tmp, f"{name}.c")
                c_file.write_text(src)
                so_tmp = Path(tmp, "lib.so")
                subprocess.run([cc, *all_flags, "-o", str(so_tmp), str(c_file)],
                               check=True, capture_output=True, timeout=300)
                os.replace(so_tmp, lib)
        return ca.external(name, str(lib)), "c"
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        return fun, f"vm (C build failed: {type(exc).__name__})"
