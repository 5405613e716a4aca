"""Passes over big data a chunk of rows at a time, in chunks of nearly equal size.

The sizes matter beyond memory: a matrix product rounds a row differently when it falls in a kernel's tail (a
block of rows left over at the end) or in a product over very few rows. Chunks of a multiple of
``ALIGN`` rows keep every row in the same place within its block as in one pass over all of them, and even sizes
leave no small last chunk, so a chunked pass gives bit for bit what one pass gives (checked on the CPU
kernels at hand: a 47-row or a 233334-row chunking of a product differed, 64-multiples did not).
"""

from __future__ import annotations

ALIGN = 64


def even_slices(n_rows: int, max_rows: int) -> list[slice]:
    """Consecutive slices covering ``range(n_rows)``, as few as keep each within about ``max_rows`` (rounded up to a
    multiple of ``ALIGN``), of nearly equal size.

    :param n_rows: rows to cover (0 gives no slices)
    :param max_rows: most rows per slice (>= 1)
    """
    if max_rows < 1:
        raise ValueError(f"max_rows must be >= 1, got {max_rows}")
    if n_rows <= 0:
        return []
    pieces = -(-n_rows // max_rows)
    even = -(-n_rows // pieces)  # ceil(n_rows / pieces)
    size = -(-even // ALIGN) * ALIGN  # rounded up to a multiple of ALIGN
    return [slice(start, min(start + size, n_rows)) for start in range(0, n_rows, size)]
