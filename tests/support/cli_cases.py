"""Run ``spm`` command lines in fresh child processes forked from a warm server (``tests/unit/test_bad_options.py``).

Each case is its own process, as a user's ``spm ...`` is: its own pid and session (``setsid``,
so a case and anything it starts can be killed as a group), its own working directory, the
case's marker in its environment (inherited by anything it starts), its stdout and stderr
captured to files, and its exit code. What it skips is the interpreter's start-up and the
imports: the children are forked by ``multiprocessing``'s forkserver, which has imported
the command line and the modules its validation uses once (``PRELOAD``), and loaded the
numba kernels that validating a trajectory runs. Measured on this 2-core VM (2026-12-16):
~0.5 s of CPU per case as ``python -m spm_cli.main``, against a few tens of ms forked.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import time

#: What the forkserver imports before it forks any case; ``cli_warm`` also loads the kernels there.
PRELOAD = ["tests.support.cli_cases", "spm_cli.main", "spm_cli.commands", "servo_loop.run_setup",
           "experiments.simulate", "experiments.launch", "experiments.sweep", "dynamics_server.process",
           "servo_loop.process", "experiments.study", "experiments.executors", "experiments.fieldbus_launch",
           "hil.canopen_sim", "spm_cli.commands.drive_cmds", "tests.support.cli_warm"]


def _child(argv: list, cwd: str, env: dict, io_dir: str) -> None:
    """The case itself: a new session in ``cwd`` with ``env``, its output to files; exits with the CLI's code.

    The exit code is also written to ``io_dir/rc`` as the last act: under load the forkserver
    sometimes loses a child's status and ``Process.exitcode`` reads 255 (CPython gh-140867,
    fixed in 3.14; reproduced here with 4 threads starting children: 4-7 in 600).
    """
    os.setsid()
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    fd_in = os.open(os.devnull, os.O_RDONLY)
    fd_out = os.open(os.path.join(io_dir, "stdout"), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    fd_err = os.open(os.path.join(io_dir, "stderr"), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd_in, 0)
    os.dup2(fd_out, 1)
    os.dup2(fd_err, 2)
    sys.argv = ["spm", *argv]
    rc = 1
    try:
        from spm_cli.main import main

        rc = main(argv)
    except SystemExit as e:  # argparse reports usage errors this way
        rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:  # noqa: BLE001 -- a traceback, as the real command would print it
        import traceback

        traceback.print_exc()
        rc = 1
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        rc = int(rc or 0)
        tmp = os.path.join(io_dir, "rc.tmp")
        with open(tmp, "w") as f:
            f.write(str(rc))
        os.replace(tmp, os.path.join(io_dir, "rc"))
        os._exit(rc)


class CaseRunner:
    """Runs command lines as forked children of one warm forkserver."""

    def __init__(self):
        from multiprocessing import forkserver

        self.ctx = mp.get_context("forkserver")
        self.ctx.set_forkserver_preload(PRELOAD)
        forkserver.ensure_running()  # started once, before any case

    def run(self, argv: list, cwd, env: dict, io_dir, timeout_s: float) -> tuple[int | None, bool, int]:
        """Run one case to its end: ``(exit code, timed out, pid)``; a case past ``timeout_s`` is killed."""
        p = self.ctx.Process(target=_child, args=(list(argv), str(cwd), dict(env), str(io_dir)), daemon=False)
        p.start()
        p.join(timeout_s)
        rc_file = os.path.join(io_dir, "rc")
        if p.exitcode is None:  # still running: kill it and everything it started
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.join(5.0)
            return p.exitcode, True, p.pid
        deadline = time.monotonic() + 5.0
        while not os.path.exists(rc_file) and _alive(p.pid) and time.monotonic() < deadline:
            time.sleep(0.01)  # a lost status (255) can come before the child is done
        if os.path.exists(rc_file):
            with open(rc_file) as f:
                return int(f.read()), False, p.pid
        return p.exitcode, False, p.pid  # it died without writing one: a signal, or a crash


def _alive(pid: int) -> bool:
    return os.path.exists(f"/proc/{pid}") and not open(f"/proc/{pid}/stat").read().split()[2] == "Z"
