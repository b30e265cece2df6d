"""The paper's box-plot rows, checked against hand-computed values."""

import numpy as np
import pytest

from edgempc.latency import paper_rows


def test_rows_of_a_known_sample():
    values = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 100.0]
    r = paper_rows(values)
    assert r["min"] == 1.0 and r["max"] == 100.0 and r["median"] == 5.0
    assert r["p25"] == 3.0 and r["p75"] == 7.0
    # IQR 4 -> fences -3 and 13: 100 is an outlier, so the upper adjacent is 8.
    assert r["lower_adjacent"] == 1.0 and r["upper_adjacent"] == 8.0
    assert r["n"] == 9 and r["mean"] == pytest.approx(136 / 9)


def test_nan_and_empty():
    assert paper_rows([np.nan, 2.0])["n"] == 1
    assert paper_rows([])["n"] == 0 and np.isnan(paper_rows([])["median"])
