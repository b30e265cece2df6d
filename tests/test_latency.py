"""The paper's box-plot rows, checked against hand-computed values."""

import numpy as np
import pytest

from edgempc.latency import ClockInfo, d1_parts, latency_series, paper_rows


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


class _Log:
    def __init__(self, topics):
        self.topics = topics

    def topic(self, name):
        return self.topics.get(name, [])


def test_d1_splits_into_the_vehicles_lateness_and_the_trip():
    # Vehicle clock = edge clock + 5 s. State 1000 ms arrives 1.5 ms after its stamp, having
    # left the vehicle 1.2 ms late; state 1020 ms has no send record (an older log).
    off_ns = 5_000_000_000
    edge = _Log(
        {
            "/edge/state": [
                {"time_boot_ms": 1000, "t_rx_ns": 1_000_000_000 - off_ns + 1_500_000},
                {"time_boot_ms": 1020, "t_rx_ns": 1_020_000_000 - off_ns + 400_000},
            ]
        }
    )
    vehicle = _Log({"/vehicle/state_sent": [{"time_boot_ms": 1000, "lag_ms": 1.2}]})
    clock = ClockInfo(off_ns, "shared_monotonic", 0.1, None)
    s = latency_series(vehicle, edge, clock)
    np.testing.assert_allclose(s.d1, [1.5, 0.4])
    np.testing.assert_allclose(s.d1_vehicle, [1.2, np.nan])
    np.testing.assert_allclose(s.d1_transit, [0.3, np.nan])
    parts = d1_parts(s)
    assert parts["vehicle"]["n"] == parts["transit"]["n"] == 1
    assert parts["transit"]["median"] == pytest.approx(0.3)
