"""The one way the package compiles its numba kernels."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

_F = TypeVar("_F", bound=Callable[..., Any])


def njit(f: _F) -> _F:
    """``numba.njit(cache=True, nogil=True)`` keeping the function's type for mypy."""
    return cast(_F, numba.njit(cache=True, nogil=True)(f))
