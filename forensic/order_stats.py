"""The median of a float array, taken in place with one selection.

``np.median`` of an even number of values selects its two middle order statistics with one
``partition`` of two ``kth``, which numpy does with its generic introselect (13 ms for the
864,000 third differences of a 24-hour vehicle); one ``kth`` takes numpy's vectorised
selection (under 1 ms), and the lower middle value is then the largest of the lower half.
The result is ``np.median``'s, bit for bit: the same two order statistics, averaged as
``np.mean`` averages two values (tested); only a median of zero may carry the other sign
(among tied zeros of both signs the two selections may pick either), which no caller can
tell: each takes the median of absolute values, or subtracts it before taking them.
"""

from __future__ import annotations

import numpy as np


def median_in_place(x: np.ndarray) -> float:
    """``np.median(x)`` of a 1-d float array, reordering ``x`` (its values are kept).

    NaN anywhere gives NaN, as ``np.median``; an empty array is an error.
    """
    n = x.size
    if n == 0:
        raise ValueError("median of an empty array")
    if bool(np.isnan(x).any()):
        return float("nan")
    half = n // 2
    x.partition(half)
    if n % 2:
        return float(x[half])
    return float((x[:half].max() + x[half]) / 2.0)
