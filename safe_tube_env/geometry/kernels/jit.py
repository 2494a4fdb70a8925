"""The compile options of the 2-D geometry kernels: :func:`jit` is ``numba.njit`` with
``cache=True`` (compiled once, then loaded from the numba cache under ``__pycache__``),
``nogil``, no fast-math and numpy's error model.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba as nb

__all__ = ["jit"]


_F = TypeVar("_F", bound=Callable[..., Any])


def jit(fn: _F) -> _F:
    """``numba.njit`` with this module's options, typed to keep ``fn``'s Python signature.

    numba's stubs type the result as a ``Dispatcher``; the cast tells type checkers that the
    compiled function is called exactly like the Python one.
    """
    return cast(_F, nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")(fn))
