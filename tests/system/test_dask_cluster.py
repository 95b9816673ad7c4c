"""The quick sweep on a real Dask cluster: a ``dask scheduler`` and two ``dask worker`` processes of this venv,
all on 127.0.0.1 (free ports chosen by the OS, dashboards off), started and always ended by the test.

The rows equal the local process pool's in every field but the wall-clock ones, and when a
worker is killed while it holds runs, the scheduler runs them again on the other worker, the
sweep says how many, and the rows are still equal.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.support.engines import DaskCluster, comparable, spm_json, store_rows, wait_for
from experiments.sweep import TEST_SLEEP_ENV

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    # each run sleeps 0.3 s first on these workers, so a worker can be killed while it holds runs
    c = DaskCluster(tmp_path_factory.mktemp("dask-cluster"), env={TEST_SLEEP_ENV: "0.3"})
    try:
        c.start_scheduler()
        for name in ("w0", "w1"):
            c.start_worker(name)
        c.workers = c.wait_workers(["w0", "w1"])
        yield c
    finally:
        c.stop()
        running = [n for n, p in c.procs.items() if p.poll() is None]
        assert not running, f"left running: {running}"


def test_the_quick_sweep_on_a_real_cluster_gives_the_local_pools_rows(cluster, quick_reference, tmp_path):
    _, ref = quick_reference
    assert cluster.address.startswith("tcp://127.0.0.1:")
    res = spm_json("sweep", "--quick", "--no-progress", "--out", tmp_path / "s", "--scheduler", cluster.address)
    eng = res["engine"]
    assert (eng["kind"], eng["scheduler"], eng["workers"], eng["workers_lost"]) == ("dask", cluster.address, 2, 0)
    assert comparable(store_rows(tmp_path / "s")) == comparable(ref["rows"])
    assert res["tolerance_ms"] == ref["tolerance_ms"] and res["points"] == len(ref["rows"])


def test_a_killed_workers_runs_are_run_again_and_the_sweep_says_so(cluster, quick_reference, tmp_path):
    _, ref = quick_reference
    out = tmp_path / "s"
    env = {k: v for k, v in os.environ.items() if k != "SPM_SCHEDULER"}
    env["SPM_SCHEDULER"] = cluster.address  # the environment's way to name the scheduler
    p = subprocess.Popen([sys.executable, "-m", "spm_cli.main", "sweep", "--quick", "--json", "--no-progress",
                          "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                         start_new_session=True)
    try:
        store = out / "points.jsonl"
        # the first row is in: both workers hold runs (17 were submitted, each takes > 0.3 s)
        wait_for(lambda: store.exists() and store.read_text().count("\n") >= 1, 120, "the first finished row")
        cluster.kill("w1")
        stdout, stderr = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, stderr
    eng = json.loads(stdout)["engine"]
    sys.stderr.write(f"\nkilled w1: {eng}\n")
    assert eng["workers_lost"] == 1 and eng["lost"][0]["worker"] == cluster.workers["w1"]
    assert 1 <= eng["retried_runs"] == eng["lost"][0]["runs"] < len(ref["rows"])
    assert f"a Dask worker was lost ({cluster.workers['w1']}) holding {eng['retried_runs']} runs" in stderr
    rows = store_rows(out)
    assert len(rows) == len(ref["rows"])  # each run written once, the lost ones too
    assert comparable(rows) == comparable(ref["rows"])
