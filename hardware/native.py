"""CasADi functions as compiled C, built once and cached by source hash.

Shared by every layer (the plant's tendon kernel and IMU model, the
estimators, the IK): the generated C is compiled with the system C compiler
into ``$TDCR_CACHE_DIR`` (default ``~/.cache/tdcr/casadi``) and loaded with
``casadi.external``. ``TDCR_NO_NATIVE=1`` refuses, and callers fall back to
CasADi's virtual machine.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

import casadi as ca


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
                               check=True, capture_output=True, timeout=600)
                os.replace(so_tmp, lib)
        return ca.external(name, str(lib)), "c"
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        return fun, f"vm (C build failed: {type(exc).__name__})"
