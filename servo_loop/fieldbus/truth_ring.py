"""The drive node's truth per SYNC in a small shared-memory ring (an mmap'd file), read by the master without blocking.

Layout: float64 rows of ``ROW`` values; row 0 is the header ``[MAGIC, VERSION, n_slots, ROW,
latest_count, 0...]``, then ``n_slots`` slots. A slot is ``[seq, count, t_ns, pose(6), legs(6),
disturbance(9)]``: ``count`` the node's SYNC count, ``t_ns`` its ``CLOCK_MONOTONIC`` time of the
SYNC (the clock the servo's samples are stamped on, shared by every process of the machine).
The writer makes ``seq`` odd while it writes and even after (a sequence lock); a reader
copies a slot and accepts it only if ``seq`` was the same even number before and after.
Integers up to 2^53 (ns since boot: 104 days) are exact in float64.
"""

from __future__ import annotations

import mmap
import os
from pathlib import Path

import numpy as np

MAGIC, VERSION = 5.0303e6, 1.0
N_SLOTS = 256
ROW = 3 + 6 + 6 + 9
FILE_NAME = "drive_node_truth.ring"
_SEQ, _COUNT, _T = 0, 1, 2
POSE, LEGS, DIST = slice(3, 9), slice(9, 15), slice(15, 24)


class _Mapped:
    def __init__(self, path: Path, create: bool, n_slots: int = N_SLOTS):
        size = (n_slots + 1) * ROW * 8
        flags = os.O_RDWR | (os.O_CREAT | os.O_TRUNC if create else 0)
        fd = os.open(path, flags, 0o644)
        try:
            if create:
                os.ftruncate(fd, size)
            else:
                size = os.fstat(fd).st_size
            self._mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self.a = np.frombuffer(self._mm, dtype=np.float64).reshape(-1, ROW)

    def close(self) -> None:
        a, self.a = self.a, None
        del a
        try:
            self._mm.close()
        except BufferError:
            pass


class TruthRingWriter:
    """The node's side: ``write(count, t_ns, pose, legs, dist)`` once per SYNC."""

    def __init__(self, path: str | Path, n_slots: int = N_SLOTS):
        self.path = Path(path)
        self._m = _Mapped(self.path, True, n_slots)
        self.n = n_slots
        h = self._m.a[0]
        h[:5] = (MAGIC, VERSION, n_slots, ROW, -1)

    def write(self, count: int, t_ns: int, pose, legs, dist) -> None:
        a = self._m.a
        s = a[1 + count % self.n]
        s[_SEQ] += 1.0  # odd: being written
        s[_COUNT] = count
        s[_T] = t_ns
        s[POSE] = pose
        s[LEGS] = legs
        s[DIST] = dist
        s[_SEQ] += 1.0  # even: complete
        a[0, 4] = count

    def close(self) -> None:
        self._m.close()


class TruthRingReader:
    """The master's side: the slot of the SYNC a sample came from, found by time; never blocks."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._m = _Mapped(self.path, False)
        h = self._m.a[0]
        if h[0] != MAGIC or h[1] != VERSION or h[3] != ROW:
            self._m.close()
            raise ValueError(f"{path} is not a drive-node truth ring")
        self.n = int(h[2])
        self._buf = np.zeros(ROW)

    def find(self, t_ns: int, window_ns: int, out: np.ndarray) -> bool:
        """Copy into ``out`` (ROW,) the newest slot whose SYNC time is in ``[t_ns, t_ns + window_ns]``.

        The node receives a SYNC shortly after the master stamps it, so the slot of a sample
        stamped ``t_ns`` is the first one at or after it. False if none (or only torn ones).
        """
        a = self._m.a
        latest = int(a[0, 4])
        if latest < 0:
            return False
        b = self._buf
        for k in range(min(self.n - 1, 64)):
            c = latest - k
            if c < 0:
                break
            s = a[1 + c % self.n]
            seq = s[_SEQ]
            b[:] = s
            if seq != s[_SEQ] or int(seq) % 2 or int(b[_COUNT]) != c:
                continue
            t = b[_T]
            if t < t_ns:
                return False  # older than the sample: the SYNC's slot is not written (yet)
            if t <= t_ns + window_ns and (k == self.n - 2 or self._older_before(c - 1, t_ns)):
                out[:] = b
                return True
        return False

    def _older_before(self, c: int, t_ns: int) -> bool:
        if c < 0:
            return True
        return self._m.a[1 + c % self.n][_T] < t_ns

    def close(self) -> None:
        self._m.close()
