"""The sweep's executor seam: the local process pool and Dask (``--scheduler local:N``) run the same points
to the same rows; Ctrl-C keeps the finished rows; a sweep begun on one engine finishes on the other."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys

import pytest

from tests.support.engines import comparable, spm, spm_json, store_rows, wait_for
from experiments import executors as E
from experiments.sweep import TEST_SLEEP_ENV, Point, quick_config, run_points, sweep
from spm_model import OptionError


@pytest.mark.parametrize("text, kind, address, workers", [
    ("tcp://127.0.0.1:8786", "dask", "tcp://127.0.0.1:8786", None),
    ("tcp://scheduler.example.org:8786", "dask", "tcp://scheduler.example.org:8786", None),
    ("tcp://[::1]:8786", "dask", "tcp://[::1]:8786", None),
    ("local:1", "local-dask", None, 1),
    ("local:4", "local-dask", None, 4),
])
def test_scheduler_values(text, kind, address, workers):
    s = E.parse_scheduler(text)
    assert (s.kind, s.address, s.workers) == (kind, address, workers)


@pytest.mark.parametrize("text", ["", "bogus", "local", "local:0", "local:-1", "local:1.5", "local:x", "local:257",
                                  "tcp://127.0.0.1", "tcp://:8786", "tcp://127.0.0.1:0", "tcp://127.0.0.1:65536",
                                  "tls://127.0.0.1:8786", "127.0.0.1:8786", "tcp://a b:1"])
def test_bad_scheduler_values_name_the_option_value_and_what_is_allowed(text):
    with pytest.raises(OptionError) as e:
        E.parse_scheduler(text)
    assert e.value.name == "--scheduler" and e.value.value == text
    assert "tcp://HOST:PORT" in e.value.allowed and "local:N" in e.value.allowed


def test_engine_selection():
    assert E.engine_from_options(None, None, env={}).kind == "pool"
    assert E.engine_from_options(None, 3, env={}).workers == 3
    assert E.engine_from_options(None, None, env={E.SCHEDULER_ENV: ""}).kind == "pool"  # empty: unset
    s = E.engine_from_options(None, None, env={E.SCHEDULER_ENV: "local:2"})
    assert (s.kind, s.workers, s.option) == ("local-dask", 2, E.SCHEDULER_ENV)
    s = E.engine_from_options("local:3", None, env={E.SCHEDULER_ENV: "local:2"})  # the option wins
    assert (s.workers, s.option) == (3, "--scheduler")
    with pytest.raises(OptionError) as e:
        E.engine_from_options(None, None, env={E.SCHEDULER_ENV: "tcp://nohost"})
    assert e.value.name == E.SCHEDULER_ENV
    with pytest.raises(OptionError) as e:  # --workers sizes the local pool only
        E.engine_from_options("local:2", 2, env={})
    assert e.value.name == "--workers"


def _refused(p, tmp_path, *names):
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert p.stdout == ""
    for n in names:
        assert n in lines[0], lines[0]
    assert not (tmp_path / "out").exists()  # refused before anything was written
    return lines[0]


def test_a_bad_spm_scheduler_is_refused_naming_it(tmp_path):
    p = spm("sweep", "--quick", "--out", tmp_path / "out", env={"SPM_SCHEDULER": "local:0"})
    _refused(p, tmp_path, "SPM_SCHEDULER", "local:0", "local:N")


def test_missing_cluster_extra_is_one_line_naming_scheduler(tmp_path):
    shim = tmp_path / "shim" / "distributed"
    shim.mkdir(parents=True)
    (shim / "__init__.py").write_text("raise ImportError(\"No module named 'distributed' (test shim)\")\n")
    env = {"PYTHONPATH": os.pathsep.join([str(shim.parent), *filter(None, [os.environ.get("PYTHONPATH")])])}
    for cmd in ("sweep", "study"):
        p = spm(cmd, "--quick", "--out", tmp_path / "out", "--scheduler", "local:2", env=env)
        _refused(p, tmp_path, "--scheduler", "local:2", "cluster")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_scheduler_that_does_not_answer_is_one_line_before_anything(tmp_path):
    addr = f"tcp://127.0.0.1:{_free_port()}"  # nothing listens there
    p = spm("sweep", "--quick", "--out", tmp_path / "out", "--scheduler", addr,
            env={"DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "1s"})
    _refused(p, tmp_path, "--scheduler", addr, "no Dask scheduler answered")


def test_local_dask_cluster_gives_the_local_pools_rows(quick_reference, tmp_path):
    _, ref = quick_reference
    res = spm_json("sweep", "--quick", "--no-progress", "--out", tmp_path / "dask", "--scheduler", "local:2")
    assert res["engine"]["kind"] == "dask-local-cluster" and res["engine"]["workers"] == 2
    assert res["engine"]["scheduler"].startswith("tcp://127.0.0.1:")
    assert ref["engine"]["kind"] == "process-pool"
    rows = store_rows(tmp_path / "dask")
    assert len(rows) == len(ref["rows"]) == res["points"]
    assert comparable(rows) == comparable(ref["rows"])  # every field but the wall-clock ones
    assert res["tolerance_ms"] == ref["tolerance_ms"] and res["doubled_at_ms"] == ref["doubled_at_ms"]
    saved = json.loads((tmp_path / "dask" / "results.json").read_text())
    assert saved["by_case"] == ref["by_case"] and saved["frozen_rms_pos_mm"] == ref["frozen_rms_pos_mm"]


class _Stop:
    """A progress callback that presses Ctrl-C once ``n`` rows are finished."""

    def __init__(self, n):
        self.n = n

    def __call__(self, done, total, t0):
        if done >= self.n:
            raise KeyboardInterrupt


def test_ctrl_c_keeps_finished_rows_and_a_dask_cluster_finishes_the_sweep(quick_reference, tmp_path):
    _, ref = quick_reference
    out = tmp_path / "s"
    with pytest.raises(KeyboardInterrupt):
        sweep(quick_config(), out, workers=2, progress=_Stop(5))
    first = (out / "points.jsonl").read_text().splitlines()
    assert len(first) == 5  # every finished row, each a whole line; the outstanding runs were cancelled
    res = spm_json("sweep", "--quick", "--no-progress", "--out", out, "--scheduler", "local:2")
    lines = (out / "points.jsonl").read_text().splitlines()
    assert lines[:5] == first and len(lines) == len(ref["rows"])  # only the missing points ran
    assert comparable(store_rows(out)) == comparable(ref["rows"])
    assert res["tolerance_ms"] == ref["tolerance_ms"]


def test_sigint_cancels_dask_runs_keeps_finished_rows_and_the_pool_finishes(quick_reference, tmp_path):
    _, ref = quick_reference
    out = tmp_path / "s"
    env = {k: v for k, v in os.environ.items() if k != "SPM_SCHEDULER"}
    env[TEST_SLEEP_ENV] = "0.2"  # inherited by the cluster's workers: runs slow enough to interrupt
    p = subprocess.Popen([sys.executable, "-m", "spm_cli.main", "sweep", "--quick", "--json", "--no-progress",
                          "--out", str(out), "--scheduler", "local:2"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    try:
        store = out / "points.jsonl"
        wait_for(lambda: store.exists() and len(store.read_text().splitlines()) >= 3, 120, "3 finished rows")
        os.killpg(p.pid, signal.SIGINT)  # what Ctrl-C does: the whole process group
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr, stderr
    assert stdout == ""
    kept = store_rows(out)
    assert 3 <= len(kept) < len(ref["rows"])
    ref_rows = comparable(ref["rows"])
    for k, r in comparable(kept).items():
        assert r == ref_rows[k]
    again = sweep(quick_config(), out, workers=2, progress=False)  # the local pool resumes it
    assert comparable(store_rows(out)) == ref_rows and len(store_rows(out)) == len(ref["rows"])
    assert again["tolerance_ms"] == ref["tolerance_ms"]


def _boom(p):
    if p.staleness == "const:5":
        raise RuntimeError("boom at const:5")
    return {"key": p.key}


def test_a_failing_run_is_reported_with_its_point_and_the_others_are_cancelled(tmp_path):
    pts = [Point("enhanced", "paper", s, duration_s=1.0) for s in ("none", "const:5", "const:50")]
    with E.PoolExecutor(1) as ex, pytest.raises(E.RunFailed) as e:
        run_points(pts, tmp_path / "points.jsonl", ex, False, {}, fn=_boom)
    msg = str(e.value)
    assert pts[1].key in msg and "boom at const:5" in msg and "process-pool" in msg
    assert e.value.point == pts[1]
    rows = [json.loads(x) for x in (tmp_path / "points.jsonl").read_text().splitlines()]
    assert pts[1].key not in {r["key"] for r in rows}
