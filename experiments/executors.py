"""Where the simulations of a sweep or a study run: one small seam, two engines.

Every simulation of ``spm sweep`` and ``spm study`` is submitted through an ``Executor``:

* ``submit(fn, point)`` -> a future (``fn`` a module-level function, ``point`` a frozen,
  pickle-able dataclass with a ``key`` string);
* ``as_completed(futures)`` -> the futures as they finish; ``result(future)`` its value (and
  the engine lets go of it);
* ``cancel(futures)`` -> the outstanding ones are dropped (Ctrl-C);
* ``describe()`` -> what ran the study, for its results and report (``kind``, workers, and
  for Dask the scheduler, lost workers and the runs they held, which were run again).

Two implementations:

* ``PoolExecutor``: the local ``ProcessPoolExecutor`` (fork), the default: nothing to install
  or start.
* ``DaskExecutor``: a ``distributed.Client`` of a running Dask scheduler
  (``--scheduler tcp://HOST:PORT`` or ``SPM_SCHEDULER``), or of an in-process ``LocalCluster``
  of N single-threaded worker processes on 127.0.0.1 (``--scheduler local:N``). ``distributed``
  is the optional ``cluster`` extra and is imported only here, only when a scheduler is asked
  for. Workers need only the installed project: the function and the point are pickled by
  reference to ``experiments.*``.

Worker loss. A worker that dies while it holds runs (running or queued on it) makes the
scheduler put those runs back and run them elsewhere; that is Dask's own rescheduling, not
code of ours (``distributed.scheduler.allowed-failures``, default 3: a run whose workers died
more often than that fails with ``KilledWorker``, which is reported as the run's error). The
runs that were put back are counted from the scheduler's ``remove-worker`` events (topic
``all``, which list the tasks the lost worker was processing) and reported. ``submit`` does
not pass ``retries=``: that option re-runs a task that *raised*, and a deterministic
simulation that raised raises again; it would only delay the error.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import signal
import sys
import threading
from dataclasses import dataclass

from spm_model import OptionError, SetupError

SCHEDULER_ENV = "SPM_SCHEDULER"
MAX_LOCAL_WORKERS = 256
ALLOWED = (f"must be tcp://HOST:PORT (a running Dask scheduler) or local:N (an in-process Dask cluster of N "
           f"workers, 1 <= N <= {MAX_LOCAL_WORKERS})")
_TCP = re.compile(r"^tcp://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]*[A-Za-z0-9])?):(\d{1,5})$")
_LOCAL = re.compile(r"^local:(\d+)$")


@dataclass(frozen=True)
class EngineSpec:
    """Which engine runs the points: ``kind`` ``"pool"`` (the default), ``"dask"`` or ``"local-dask"``."""

    kind: str = "pool"
    address: str | None = None  # dask: tcp://HOST:PORT
    workers: int | None = None  # pool: its size (None: every core); local-dask: N
    option: str = "--scheduler"  # where the value came from (--scheduler or SPM_SCHEDULER), for errors
    text: str | None = None  # the value as given

    @property
    def uses_dask(self) -> bool:
        return self.kind in ("dask", "local-dask")


def parse_scheduler(text: str, option: str = "--scheduler") -> EngineSpec:
    """``tcp://HOST:PORT`` or ``local:N``; anything else is an OptionError naming ``option``."""
    t = str(text).strip()
    m = _TCP.match(t)
    if m:
        port = int(m.group(2))
        if not 1 <= port <= 65535:
            raise OptionError(option, text, f"{ALLOWED}; the port must be in 1..65535")
        return EngineSpec("dask", address=t, option=option, text=text)
    m = _LOCAL.match(t)
    if m:
        n = int(m.group(1))
        if not 1 <= n <= MAX_LOCAL_WORKERS:
            raise OptionError(option, text, ALLOWED)
        return EngineSpec("local-dask", workers=n, option=option, text=text)
    raise OptionError(option, text, ALLOWED)


def engine_from_options(scheduler: str | None, workers: int | None = None, env=None) -> EngineSpec:
    """The engine a command's ``--scheduler`` / ``--workers`` and ``SPM_SCHEDULER`` select.

    ``--scheduler`` wins over ``SPM_SCHEDULER``; an empty ``SPM_SCHEDULER`` counts as unset
    (the local pool). ``--workers`` sizes the local pool only. A scheduler is checked for
    ``distributed`` here, so a missing extra fails before anything runs.
    """
    env = os.environ if env is None else env
    if scheduler is not None:
        spec = parse_scheduler(scheduler, "--scheduler")
    elif env.get(SCHEDULER_ENV, "").strip():
        spec = parse_scheduler(env[SCHEDULER_ENV], SCHEDULER_ENV)
    else:
        return EngineSpec("pool", workers=workers)
    if workers is not None:
        raise OptionError("--workers", workers, f"sizes the local process pool; with {spec.option} "
                                                   f"{spec.text} the Dask workers run the points (local:N for N "
                                                   f"local ones)")
    require_distributed(spec)
    return spec


def require_distributed(spec: EngineSpec) -> None:
    """A clear one-line error naming the option when the ``cluster`` extra is not installed."""
    try:
        import distributed  # noqa: F401
    except ImportError as e:
        raise SetupError(f"{spec.option} {spec.text}: needs the optional 'cluster' extra (Dask distributed), "
                                                     f"which is not installed ({e}): pip install "
                                                     f"'stewart-rt[cluster]' (or .[cluster] in the source tree)"
                             ) from None


class RunFailed(RuntimeError):
    """A run raised (or its workers kept dying): the point, the engine and the cause, in one message."""

    def __init__(self, point, engine: str, cause: BaseException):
        self.point = point
        self.cause = cause
        super().__init__(f"the run {point.key} failed on {engine}: {type(cause).__name__}: {cause}")


class PoolExecutor:
    """The local ``ProcessPoolExecutor`` (fork start method), today's behaviour and the default."""

    def __init__(self, workers: int | None = None):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.workers = workers or max(1, os.cpu_count() or 1)
        self._ex = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("fork"))

    def submit(self, fn, point):
        return self._ex.submit(fn, point)

    def as_completed(self, futures):
        from concurrent.futures import as_completed

        return as_completed(futures)

    def result(self, fut):
        return fut.result()

    def cancel(self, futures) -> None:
        for f in futures:
            f.cancel()

    def lost(self) -> list[dict]:
        return []  # a dead pool process breaks the whole pool (BrokenProcessPool): an error, not a retry

    def describe(self) -> dict:
        return {"kind": "process-pool", "workers": self.workers}

    def close(self) -> None:
        self._ex.shutdown(wait=True, cancel_futures=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def dask_key(point) -> str:
    """The task key of a point: the same point is the same task on any client (its result is deterministic)."""
    return "spm-run-" + hashlib.sha1(point.key.encode()).hexdigest()[:24]


class DaskExecutor:
    """A ``distributed.Client``: of the scheduler at ``spec.address``, or of a LocalCluster on 127.0.0.1."""

    def __init__(self, spec: EngineSpec):
        require_distributed(spec)
        from distributed import Client

        self.spec = spec
        self.cluster = None
        self._lock = threading.Lock()
        self._events: list[dict] = []
        self._keys: dict[str, object] = {}  # task key -> point, of everything this client submitted
        if spec.kind == "local-dask":
            from distributed import LocalCluster

            # loopback only, no dashboard, one thread per worker process (the simulation is Python-bound).
            # The worker processes start with SIGINT ignored (inherited through exec): a Ctrl-C reaches the whole
            # process group, and only this process should act on it (cancel, close the cluster), not every worker
            # with a traceback of its own. The cluster's start-up (about a second) ignores Ctrl-C too.
            main = threading.current_thread() is threading.main_thread()
            old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
            try:
                self.cluster = LocalCluster(n_workers=spec.workers, threads_per_worker=1, processes=True,
                                            host="127.0.0.1", scheduler_port=0, dashboard_address=None,
                                            worker_dashboard_address=None, silence_logs=logging.ERROR,
                                            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
            finally:
                if old is not None:
                    signal.signal(signal.SIGINT, old)
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(spec.address)  # timeout: dask's distributed.comm.timeouts.connect
            except (OSError, TimeoutError) as e:
                raise SetupError(f"{spec.option} {spec.text}: no Dask scheduler answered there "
                                                             f"({type(e).__name__}: {e})") from None
        self.address = self.client.scheduler.address
        self.n_workers = len(self.client.scheduler_info(n_workers=-1).get("workers", {}))
        if self.n_workers == 0:  # not an error (workers may join later), but say why nothing moves
            sys.stderr.write(f"spm: the Dask scheduler at {self.address} has no workers yet; the runs wait for "
                             f"them\n")
        self.client.subscribe_topic("all", self._on_event)

    def _on_event(self, event) -> None:
        _, msg = event
        if isinstance(msg, dict) and msg.get("action") == "remove-worker":
            with self._lock:
                self._events.append(msg)

    def submit(self, fn, point):
        key = dask_key(point)
        with self._lock:
            self._keys[key] = point
        return self.client.submit(fn, point, key=key, pure=False)

    def as_completed(self, futures):
        from distributed import as_completed

        return as_completed(list(futures))

    def result(self, fut):
        try:
            return fut.result()
        finally:
            fut.release()  # nothing stays on the workers: a worker lost later cannot take a result with it

    def cancel(self, futures) -> None:
        futures = [f for f in futures if not f.done()]
        if futures:
            self.client.cancel(futures)

    def lost(self) -> list[dict]:
        """Every worker that left unexpectedly while it held runs of this client: its address and those runs."""
        with self._lock:
            events = list(self._events)
            keys = dict(self._keys)
        out = []
        for ev in events:
            held = sorted(k for k in ev.get("processing-tasks", ()) if k in keys)
            held += sorted(k for k in ev.get("lost-computed-tasks", ()) if k in keys and k not in held)
            if held:
                out.append({"worker": ev.get("worker"), "expected": bool(ev.get("expected")), "keys": held,
                            "runs": [keys[k].key for k in held]})
        return out

    def describe(self) -> dict:
        lost = self.lost()
        retried = {k for e in lost for k in e["keys"]}
        return {"kind": "dask" if self.spec.kind == "dask" else "dask-local-cluster", "scheduler": self.address,
                "workers": self.n_workers, "workers_lost": len(lost), "retried_runs": len(retried),
                "lost": [{"worker": e["worker"], "runs": len(e["keys"])} for e in lost]}

    def close(self) -> None:
        try:
            self.client.unsubscribe_topic("all")
        except Exception:  # noqa: BLE001 -- the scheduler may be gone already; closing is all that is left
            pass
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_executor(spec: EngineSpec | None = None):
    """The executor of ``spec`` (default: the local process pool); use it as a context manager."""
    spec = spec if spec is not None else EngineSpec()
    if spec.uses_dask:
        return DaskExecutor(spec)
    return PoolExecutor(spec.workers)
