"""Compile and cache every numba kernel once (``make install`` runs it): ``python -m experiments.precompile``.

Numba compiles a kernel the first time it is called and keeps the machine code in the
``__pycache__`` beside its source (``cache=True`` on every kernel), so only the first run on a
fresh clone pays for it: 37 s before both processes of a launch were ready, against 2.4 s once
cached (measured 16 December on this VM). This runs the same warm-ups the processes run before
their loops start (the servo's ``build``, the dynamics server's ``warm_up``, a throw-away
simulation of each controller, the gate's plausibility check), so that the first ``make demo``
starts at once. It opens no socket and writes nothing but numba's cache.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path


def precompile(log=lambda s: print(s, file=sys.stderr, flush=True)) -> dict:
    """Warm every process's kernels; returns the seconds each step took."""
    steps: dict[str, float] = {}

    def step(name, fn):
        t0 = time.perf_counter()
        fn()
        steps[name] = round(time.perf_counter() - t0, 2)
        log(f"precompile: {name} ({steps[name]:.1f} s)")

    def servo():
        from servo_loop.process import ServoProcessConfig, build

        with tempfile.TemporaryDirectory(prefix="spm-precompile-") as d:
            build(ServoProcessConfig(no_auth=True, run={"duration_s": 0.05}), Path(d))

    def server():
        from dynamics_server.process import DynamicsServer, ServerConfig

        DynamicsServer(ServerConfig(no_auth=True)).warm_up()

    def simulation():
        from .simulate import RunOptions, SimulationSetup, warm_up_kernels

        for controller in ("enhanced", "conventional", "pid"):
            warm_up_kernels(SimulationSetup(RunOptions(duration_s=0.05, controller=controller)))

    log("precompile: compiling the numba kernels once, into their cache (a fresh clone's first run is then "
        "as fast as any)")
    step("servo process", servo)
    step("dynamics server", server)
    step("simulation", simulation)
    return steps


if __name__ == "__main__":
    t = time.perf_counter()
    precompile()
    print(f"precompile: done in {time.perf_counter() - t:.1f} s", file=sys.stderr)
