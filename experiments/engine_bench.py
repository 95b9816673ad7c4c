"""Throughput of the sweep's engines: ``python -m experiments.engine_bench [--runs 40] [--duration 2]``.

Runs the same fixed set of points (the paper's trajectory, enhanced and conventional SMC in
turn, ``pc:2:3``, seeds 0..N-1, ``--duration`` s each) on the local process pool and on
in-process Dask clusters (``local:N``), and prints one JSON line per engine: the start-up time
of the engine, the wall time from the first submit to the last row, runs per second over that
time, and the CPU seconds the runs themselves took (``process_time`` inside the workers), for
``--repeat`` interleaved rounds. Then
the CPU seconds of one 10 s paper run (median of ``--cpu-runs``, in this process, warm), and
what a 10,000-run study of such runs costs in CPU hours. Nothing is written to disk.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time


def timed_run(p) -> dict:
    """``run_point`` plus the CPU seconds it took in its worker process."""
    from .sweep import run_point

    c0 = time.process_time()
    row = run_point(p)
    return {"key": row["key"], "cpu_s": time.process_time() - c0, "pid": os.getpid()}


def bench(spec, points) -> dict:
    from .executors import open_executor

    t0 = time.perf_counter()
    with open_executor(spec) as ex:
        t1 = time.perf_counter()
        futs = [ex.submit(timed_run, p) for p in points]
        rows = [ex.result(f) for f in ex.as_completed(futs)]
        t2 = time.perf_counter()
        kind = ex.describe()["kind"]
    return {"engine": kind, "workers": spec.workers, "startup_s": t1 - t0, "wall_s": t2 - t1, "runs": len(rows),
            "runs_per_s": len(rows) / (t2 - t1), "cpu_s": sum(r["cpu_s"] for r in rows),
            "processes": len({r["pid"] for r in rows})}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.engine_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--cpu-runs", type=int, default=5, help="10 s paper runs for the CPU cost of one run")
    ap.add_argument("--engines", default="pool:1,pool:2,local:1,local:2,local:4")
    ap.add_argument("--repeat", type=int, default=1, help="rounds over the engines (interleaved, against drift)")
    a = ap.parse_args(argv)
    from .executors import EngineSpec, parse_scheduler
    from .sweep import Point, run_point

    points = [Point(("enhanced", "conventional")[i % 2], "paper", "pc:2:3", duration_s=a.duration, seed=i)
              for i in range(a.runs)]
    print(json.dumps({"load_avg_1_5_15": os.getloadavg(), "cpus": os.cpu_count(), "runs": a.runs,
                      "duration_s": a.duration}), flush=True)
    for r in range(a.repeat):
        for e in a.engines.split(","):
            spec = EngineSpec("pool", workers=int(e.split(":")[1])) if e.startswith("pool:") else parse_scheduler(e)
            print(json.dumps({"engine_option": e, "round": r, **bench(spec, points),
                              "load_avg_1": os.getloadavg()[0]}), flush=True)
    run_point(Point("enhanced", "paper", "pc:2:3", duration_s=0.1))  # compile and warm in this process
    cpu = []
    for i in range(a.cpu_runs):
        c0 = time.process_time()
        run_point(Point(("enhanced", "conventional")[i % 2], "paper", "pc:2:3", duration_s=10.0, seed=i))
        cpu.append(time.process_time() - c0)
    med = statistics.median(cpu)
    print(json.dumps({"cpu_s_per_10s_paper_run": cpu, "median": med, "cpu_hours_for_10000_runs": med * 1e4 / 3600,
                      "load_avg_1_5_15": os.getloadavg()}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
