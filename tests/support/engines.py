"""Helpers for the tests of the sweep's engines: the CLI in a subprocess, rows to compare, a real Dask cluster."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from experiments.sweep import WALL_CLOCK_FIELDS

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent


def spm(*args, env=None, timeout=300, **kw) -> subprocess.CompletedProcess:
    """``python -m spm_cli.main ARGS`` with ``SPM_SCHEDULER`` unset unless ``env`` sets it."""
    e = {k: v for k, v in os.environ.items() if k != "SPM_SCHEDULER"}
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "spm_cli.main", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=e, **kw)


def spm_json(*args, env=None, timeout=300) -> dict:
    p = spm(*args, "--json", env=env, timeout=timeout)
    assert p.returncode == 0, p.stderr[-4000:]
    return json.loads(p.stdout)


def comparable(rows) -> dict:
    """``{key: row without its wall-clock fields}`` of rows (a list, or a dict keyed by point key)."""
    rows = rows.values() if isinstance(rows, dict) else rows
    return {r["key"]: {k: v for k, v in r.items() if k not in WALL_CLOCK_FIELDS} for r in rows}


def store_rows(out: Path) -> list[dict]:
    """Every row of a sweep directory's ``points.jsonl`` (each line must be a whole JSON row)."""
    return [json.loads(line) for line in (out / "points.jsonl").read_text().splitlines()]


def wait_for(pred, timeout_s: float, what: str, poll_s: float = 0.05):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


class DaskCluster:
    """A real ``dask scheduler`` and ``dask worker`` processes from this venv, bound to 127.0.0.1 only.

    The scheduler picks a free port (``--port 0``) and writes its address to a scheduler file;
    dashboards are off and every HTTP endpoint is on 127.0.0.1 with an OS-chosen port. Each
    process is in its own session, so ``stop()`` ends it and nothing else. Workers run
    ``--no-nanny --nthreads 1``: the worker process is the one that is killed.
    """

    def __init__(self, root: Path, env=None):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.env = {k: v for k, v in os.environ.items() if k != "SPM_SCHEDULER"}
        self.env.update(env or {})
        self.file = self.root / "scheduler.json"
        self.procs: dict[str, subprocess.Popen] = {}
        self.address: str | None = None

    def _start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = (self.root / f"{name}.log").open("w")
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=self.env,
                             cwd=self.root, start_new_session=True)
        self.procs[name] = p
        return p

    def start_scheduler(self) -> str:
        self._start("scheduler", [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                                  "--no-dashboard", "--dashboard-address", "127.0.0.1:0", "--no-show",
                                  "--scheduler-file", str(self.file)])

        def ready():
            if self.procs["scheduler"].poll() is not None:
                raise AssertionError("dask scheduler exited: " + self.log("scheduler"))
            try:
                return json.loads(self.file.read_text())["address"]
            except (OSError, ValueError, KeyError):
                return None

        self.address = wait_for(ready, 60, "the dask scheduler's address")
        return self.address

    def start_worker(self, name: str) -> subprocess.Popen:
        return self._start(name, [str(BIN / "dask"), "worker", "--scheduler-file", str(self.file),
                                  "--host", "127.0.0.1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0",
                                  "--nthreads", "1", "--no-nanny", "--name", name, "--death-timeout", "60"])

    def wait_workers(self, names, timeout_s: float = 90) -> dict:
        """``{worker name: address}`` once the named workers are registered, read from the scheduler's log.

        (Not through a Client: this test process stays free of distributed's threads, because other tests
        fork the local process pool from it.)
        """
        import re

        def registered():
            for name in names:
                p = self.procs[name]
                if p.poll() is not None:
                    raise AssertionError(f"dask worker {name} exited: " + self.log(name))
            found = dict((n, a) for a, n in re.findall(r"Register worker addr: (\S+) name: (\S+)",
                                                        self.log("scheduler", 10 ** 7)))
            return found if all(n in found for n in names) else None

        return wait_for(registered, timeout_s, f"dask workers {list(names)}", poll_s=0.2)

    def log(self, name: str, tail: int = 3000) -> str:
        try:
            return (self.root / f"{name}.log").read_text()[-tail:]
        except OSError:
            return ""

    def kill(self, name: str) -> None:
        p = self.procs[name]
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(10)

    def stop(self) -> None:
        """End every process this cluster started (workers first), SIGTERM then SIGKILL; leave nothing running."""
        for name in sorted(self.procs, key=lambda n: n == "scheduler"):
            p = self.procs[name]
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    continue
        for name, p in self.procs.items():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(10)
