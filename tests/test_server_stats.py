"""The dynamics server's own statistics: memory resident from the start, a ring of recent cycles."""

import os

import numpy as np

from dynamics_server.process import ServerStats


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def test_the_buffers_are_resident_from_the_start_not_as_they_fill():
    # np.zeros maps its pages on first write: a server filling it grew ~0.3 MB/min for 9 min
    before = _rss_mb()
    st = ServerStats(keep=1_000_000)  # 2 x 8 MB
    built = _rss_mb()
    for i in range(0, 1_000_000, 1):
        st.add(1.0, 2.0)
    filled = _rss_mb()
    assert built - before > 14.0
    assert filled - built < 1.0


def test_the_ring_keeps_the_last_cycles():
    st = ServerStats(keep=100)
    for i in range(250):
        st.add(float(i), 2.0 * i)
    s = st.summary()
    assert st.n == 250
    assert s["compute_us"]["max"] == 249.0
    assert s["compute_us"]["p50"] == np.percentile(np.arange(150, 250), 50)
    assert ServerStats(keep=10).summary()["compute_us"]["p50"] is None
