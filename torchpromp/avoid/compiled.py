"""numba for the avoidance engine's loops: the decorator (machine code cached where it
can be), and the small dense Cholesky they solve their fixed active sets with."""

from __future__ import annotations

import math

from numba import njit

__all__ = ["cho_solve", "cholesky", "compiled"]


def compiled(fn):
    """``numba.njit``, its machine code cached next to the function's module (or in
    the user's cache folder); compiled in every process where neither can be
    written."""
    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # numba: no writable place for its cache
        return njit(nogil=True)(fn)


@compiled
def cholesky(mat, low, k):  # pragma: no cover - compiled
    """The lower Cholesky factor of ``mat[:k, :k]`` (symmetric) into ``low``, and
    whether it is positive definite (relative to its diagonal)."""
    top = 0.0
    for a in range(k):
        top = max(top, mat[a, a])
    for a in range(k):
        for c in range(a + 1):
            s = mat[a, c]
            for j in range(c):
                s -= low[a, j] * low[c, j]
            if a == c:
                if not s > 1e-14 * top:
                    return False
                low[a, a] = math.sqrt(s)
            else:
                low[a, c] = s / low[c, c]
    return True


@compiled
def cho_solve(low, k, rhs, out):  # pragma: no cover - compiled
    """``out[:k]`` solves ``low low^T out = rhs`` (the first ``k`` of each)."""
    for a in range(k):
        s = rhs[a]
        for j in range(a):
            s -= low[a, j] * out[j]
        out[a] = s / low[a, a]
    for a in range(k - 1, -1, -1):
        s = out[a]
        for j in range(a + 1, k):
            s -= low[j, a] * out[j]
        out[a] = s / low[a, a]
