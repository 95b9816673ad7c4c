"""The per-tick record: named float64 columns, kept in memory or written to disk as the run goes.

One row per servo tick: the loop fills its tick row (``COLUMNS``, read by the ``TickView`` too)
and hands it, read-only, to the record's ``append``. ``MemoryRecord`` preallocates the whole run (``spm simulate``);
``FileRecord`` appends rows to ``record.bin`` (raw little-endian float64, ``record.json``
beside it names the columns) and flushes at least every ``flush_ms``, so a killed process
leaves every row up to the last flush readable; ``close`` also writes ``record.npy``.
``load_record(dir)`` reads either form into a dict of columns (numpy arrays), and
``pandas.DataFrame(load_record(dir))`` works directly.
"""

from __future__ import annotations

import json
import os
import time
from abc import ABC, abstractmethod
from pathlib import Path

import numpy as np

LEG = 6


def _columns():
    cols = ["t_s", "tick", "wake_late_us", "dt_us", "read_us", "poll_us", "update_us", "write_us", "publish_us",
            "compute_us"]
    for name in ("l_meas", "ld_meas", "l_des", "ld_des", "s", "u_cmd", "phi_hat", "l_true"):
        cols += [f"{name}{j + 1}" for j in range(LEG)]
    for name in ("pose_true", "pose_des"):
        cols += [f"{name}_{c}" for c in ("x", "y", "z", "alpha", "beta", "gamma")]
    cols += [f"w_hat_{c}" for c in ("fx", "fy", "fz", "mx", "my", "mz")]
    cols += [f"dist_{c}" for c in ("fx", "fy", "fz", "mx", "my", "mz", "abx", "aby", "abz")]
    cols += ["snap_seq", "snap_state_seq", "staleness_ms", "dyn_status", "drive_state", "drive_status",
             "write_status", "missed_total", "supervisor", "snap_new", "snap_transport_us", "snap_compute_us",
             "wake_ns", "prepare_us", "read_cpu_us", "update_cpu_us", "tick_cpu_us"]
    # wake_ns: the tick's wake-up on the servo's CLOCK_MONOTONIC (exact below 104 days); prepare_us:
    # the time ``Drive.prepare`` took in the wait before this tick (NaN if it was not called);
    # read_cpu_us, update_cpu_us, tick_cpu_us: the servo thread's CPU time (``time.thread_time_ns``)
    # of read + poll, of update, and of the whole tick (read to publish), beside the wall-clock
    # read_us .. compute_us, so that time the machine took the CPU away is told apart from the code's
    # own cost (real-time runs only; NaN in virtual time, where wall time is only the simulation's speed)
    return cols


COLUMNS = tuple(_columns())
INDEX = {c: i for i, c in enumerate(COLUMNS)}


def col(name: str) -> int:
    return INDEX[name]


def block(prefix: str) -> slice:
    """The contiguous columns of one block as a slice: ``prefix1..prefix6`` for a leg block (``"s"``,
    ``"l_meas"``), or every ``prefix_*`` column (``"pose_true"``, ``"w_hat"``, ``"dist"``)."""
    if f"{prefix}1" in INDEX:
        idx = [INDEX[f"{prefix}{j + 1}"] for j in range(LEG)]
    else:
        p = prefix if prefix.endswith("_") else prefix + "_"
        idx = [i for c, i in INDEX.items() if c.startswith(p)]
    if not idx or idx != list(range(idx[0], idx[0] + len(idx))):
        raise KeyError(f"no contiguous block of record columns {prefix!r}")
    return slice(idx[0], idx[-1] + 1)


class Record(ABC):
    """Where the loop's tick rows go: ``append`` once per tick (no blocking, no allocation), ``close`` at the end."""

    n: int  # rows kept so far

    @abstractmethod
    def append(self, row: np.ndarray, now_ns: int) -> None:
        """Keep a copy of this tick's row (``len(COLUMNS)`` float64); ``now_ns`` paces any flushing."""

    @abstractmethod
    def close(self) -> None:
        """Make everything kept durable; safe to call twice."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class MemoryRecord(Record):
    """The whole run in one preallocated (n_rows, n_cols) array; rows beyond ``n_rows`` are not kept."""

    def __init__(self, n_rows: int):
        self.data = np.full((n_rows, len(COLUMNS)), np.nan)
        self.n = 0

    def append(self, row: np.ndarray, now_ns: int = 0) -> None:
        if self.n < self.data.shape[0]:
            self.data[self.n] = row
            self.n += 1

    def columns(self) -> dict:
        return {c: self.data[: self.n, i] for i, c in enumerate(COLUMNS)}

    def close(self) -> None:
        pass


class FileRecord(Record):
    """Rows appended to ``dir/record.bin`` in chunks, flushed at least every ``flush_ms``.

    ``every``: keep one tick in this many (long soak runs); the summary statistics of the loop
    come from its histograms, which see every tick.
    """

    def __init__(self, directory: Path, chunk_rows: int = 100, flush_ms: float = 100.0, meta: dict | None = None,
                 every: int = 1):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "record.json").write_text(json.dumps({"columns": list(COLUMNS), "dtype": "<f8",
                                                          "meta": {**(meta or {}), "every": every}}, indent=1))
        self.every = max(1, int(every))
        self._skip = 0
        self._f = open(self.dir / "record.bin", "wb", buffering=0)
        self.buf = np.full((chunk_rows, len(COLUMNS)), np.nan)
        self.i = 0
        self.n = 0
        self.flush_ns = int(flush_ms * 1e6)
        self._last_flush = time.monotonic_ns()
        self.closed = False

    def append(self, row: np.ndarray, now_ns: int) -> None:
        self._skip += 1
        if self._skip >= self.every:
            self._skip = 0
            self.buf[self.i] = row
            self.i += 1
            self.n += 1
        if self.i >= self.buf.shape[0] or (self.i and now_ns - self._last_flush >= self.flush_ns):
            self.flush(now_ns)

    def flush(self, now_ns: int | None = None) -> None:
        if self.i:
            self._f.write(self.buf[: self.i].astype("<f8", copy=False).tobytes())
            self.i = 0
        self._last_flush = time.monotonic_ns() if now_ns is None else now_ns

    def close(self) -> None:
        if self.closed:
            return
        self.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        self.closed = True
        cols = load_record(self.dir)
        np.save(self.dir / "record.npy", np.column_stack([cols[c] for c in COLUMNS]) if cols["t_s"].size else
                np.zeros((0, len(COLUMNS))))


def load_record(directory) -> dict:
    """Columns of a run directory's record (from ``record.bin``, or ``record.npy``), whole rows only."""
    d = Path(directory)
    meta = json.loads((d / "record.json").read_text()) if (d / "record.json").exists() else {"columns": COLUMNS}
    cols = meta["columns"]
    if (d / "record.bin").exists():
        raw = (d / "record.bin").read_bytes()
        n = len(raw) // (8 * len(cols))
        a = np.frombuffer(raw[: n * 8 * len(cols)], dtype="<f8").reshape(n, len(cols))
    else:
        a = np.load(d / "record.npy")
    return {c: a[:, i].copy() for i, c in enumerate(cols)}


def write_csv(columns: dict, path: Path) -> None:
    """The record as CSV (pandas.read_csv and numpy.genfromtxt read it directly)."""
    names = list(columns)
    a = np.column_stack([columns[c] for c in names]) if names else np.zeros((0, 0))
    np.savetxt(path, a, delimiter=",", header=",".join(names), comments="", fmt="%.9g")
