"""Calling CasADi functions on the hot path without allocation.

:class:`FastFunction` binds preallocated numpy arrays to a CasADi
``Function.buffer()``; one call then costs well under a microsecond plus the
function's own arithmetic, instead of tens of microseconds of numpy<->DM
conversion.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from hardware.native import cache_dir, compile_native

__all__ = ["FastFunction", "cache_dir", "compile_native"]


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
