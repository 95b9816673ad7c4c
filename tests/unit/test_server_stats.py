"""The dynamics server's own statistics: memory resident from the start, a ring of recent cycles."""

import subprocess
import sys

import numpy as np

from dynamics_server.process import ServerStats


_PROBE = """
import os
from dynamics_server.process import ServerStats

def rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20

before = rss_mb()
st = ServerStats(keep=1_000_000)  # 2 x 8 MB
built = rss_mb()
for i in range(1_000_000):
    st.add(1.0, 2.0)
print(before, built, rss_mb())
"""


def test_the_buffers_are_resident_from_the_start_not_as_they_fill():
    # np.zeros maps its pages on first write: a server filling it grew ~0.3 MB/min for 9 min.
    # Measured in a fresh interpreter: in this one, memory freed by earlier tests may already be
    # resident and be handed out again, so an allocation would not show in the RSS at all.
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120, check=True)
    before, built, filled = (float(x) for x in out.stdout.split())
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
