"""The drive conformance suite: what every implementation of ``servo_loop.drive.Drive`` must do.

The tests live in :class:`DriveConformance` and use only the public contract of
``servo_loop/drive.py``. They run against *drive factories*: zero-argument callables that
return a :class:`DriveUnderTest` (or a ``(drive, clock)`` / ``(drive, clock, inject_fault)``
tuple). The registry is :data:`BUILTIN_FACTORIES` (the simulated drive over the HIL plant)
plus whatever ``SPM_DRIVE_FACTORY=module:callable[,module:callable...]`` names, so the author
of a real drive runs::

    SPM_DRIVE_FACTORY=mydrive:make pytest tests/unit/test_drive_conformance.py

without editing the project (``docs/writing_a_drive.md``). Time is the caller's: every test
steps the factory's clock one servo period at a time (``clock.sleep_until``), so with a
:class:`servo_loop.clock.VirtualClock` the suite is deterministic and fast, and with a real
clock it runs in real time against hardware.

Units: forces in N (positive extends a leg), positions in m, times in ns.
"""

from __future__ import annotations

import enum
import fnmatch
import importlib
import inspect
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np
import pytest

from servo_loop.drive import N_AXES, Drive, DriveCommand, DriveState, EncoderSample, FaultCode, Status
from spm_model import PlatformModel, PlatformParams, default_params

ENV_VAR = "SPM_DRIVE_FACTORY"

S, C = DriveState, DriveCommand

# The CiA 402 power state machine as this contract defines it (IEC 61800-7-201 transition
# numbers in the comments). Every other (state, command) pair must be refused with
# ``Status.REFUSED`` and leave the state unchanged. Self-loops are the level-triggered
# controlword held steady. Transition 16 (QUICK_STOP_ACTIVE -> OPERATION_ENABLED, optional in
# CiA 402) is not part of this contract.
EXPECTED_TRANSITIONS: dict[tuple[DriveState, DriveCommand], DriveState] = {
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 2
    (S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.SWITCH_ON_DISABLED, C.QUICK_STOP): S.SWITCH_ON_DISABLED,
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): S.SWITCHED_ON,  # 3
    (S.READY_TO_SWITCH_ON, C.SHUTDOWN): S.READY_TO_SWITCH_ON,
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 7
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 7
    (S.SWITCHED_ON, C.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 4
    (S.SWITCHED_ON, C.SWITCH_ON): S.SWITCHED_ON,
    (S.SWITCHED_ON, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 6
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 10
    (S.SWITCHED_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 10
    (S.OPERATION_ENABLED, C.ENABLE_OPERATION): S.OPERATION_ENABLED,
    (S.OPERATION_ENABLED, C.DISABLE_OPERATION): S.SWITCHED_ON,  # 5
    (S.OPERATION_ENABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 8
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 9
    (S.OPERATION_ENABLED, C.QUICK_STOP): S.QUICK_STOP_ACTIVE,  # 11
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 12
    (S.QUICK_STOP_ACTIVE, C.QUICK_STOP): S.QUICK_STOP_ACTIVE,
}
# FAULT: only FAULT_RESET leaves it (transition 15, to SWITCH_ON_DISABLED).

# the states a drive reaches from SWITCH_ON_DISABLED by commands alone
COMMAND_REACHABLE_STATES = (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED,
                            S.QUICK_STOP_ACTIVE)
DISABLED_STATES = (S.NOT_READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON)
_BAD_FOR_MOTION = int(Status.NOT_ENABLED | Status.FAULT | Status.LIMITED | Status.NON_FINITE | Status.REFUSED)


# ====================================================================== what a factory returns
@dataclass
class DriveUnderTest:
    """One fresh drive, not yet opened, and what the suite needs to know about it.

    ``clock`` provides ``now_ns()`` and ``sleep_until(deadline_ns) -> wake_ns`` (the servo's
    clock seam: :class:`servo_loop.clock.VirtualClock` for a simulated plant,
    :class:`servo_loop.clock.RealClock` for hardware); a bare ``now_ns`` callable is accepted
    and treated as a real clock.
    """

    drive: Drive
    clock: Any
    # provoke a fault: ``inject_fault(now_ns)``; None skips the fault tests (a drive method of
    # that name is used when present)
    inject_fault: Callable[[int], Any] | None = None
    # the platform and actuator the drive is mounted on: metres per count, peak force, home lengths
    params: PlatformParams = field(default_factory=default_params)
    # the platform starts at the home pose (checks the six positions against the home leg lengths)
    starts_at_home: bool = True
    # leg forces that hold the platform still where it starts (N); None: static forces at home
    hold_force_n: np.ndarray | None = None
    # ``position_m - counts * metres_per_count`` (m): 0 for counts referred to the leg length
    # (absolute or homed counts); a drive whose counts start from an arbitrary zero sets its offset
    counts_offset_m: float | np.ndarray = 0.0
    # encoder counts a braked, still axis may dither by (0 for a simulation)
    still_tolerance_counts: int = 1
    # how old a sample may be when read (``now - sample_time_ns``), ns: 0 means "latched at now"
    max_sample_age_ns: int = 0
    period_ns: int = 1_000_000
    # called after the drive is closed (release a bus master, a rig, ...)
    teardown: Callable[[], Any] | None = None


@dataclass(frozen=True)
class FactorySpec:
    """A registered drive factory: its test id, the callable, and its known deviations.

    ``known_deviations`` maps patterns (``*`` and ``?`` wildcards) of test keys (``test_name`` or
    ``test_name[param-param]``, parameters in declaration order, without the factory) to the
    reason; matching tests run as ``xfail(strict=True)`` for this factory only, so a known bug
    stays documented and its fix is noticed.
    """

    name: str
    make: Callable[[], Any]
    known_deviations: Mapping[str, str] = field(default_factory=dict)


class ConformanceConfigError(RuntimeError):
    """``SPM_DRIVE_FACTORY`` names something that cannot be used as a factory."""


def call_factory(make: Callable[..., Any]) -> Any:
    """Call a factory; one taking a required first argument (the servo's ``make_drive(params, ...)``
    convention of ``hil.factory``) gets the default :class:`PlatformParams`."""
    try:
        sig = inspect.signature(make)
    except (TypeError, ValueError):
        return make()
    required = [p for p in sig.parameters.values()
                if p.default is p.empty and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    return make(default_params()) if required else make()


def as_drive_under_test(made: Any) -> DriveUnderTest:
    """Normalise what a factory returned into a :class:`DriveUnderTest`.

    Accepted: a :class:`DriveUnderTest`; ``(drive, clock)``; ``(drive, clock, inject_fault)``;
    a bare :class:`Drive`, which then runs on the real clock (``servo_loop.clock.RealClock``).
    """
    if isinstance(made, Drive):
        from servo_loop.clock import RealClock

        made = (made, RealClock())
    if isinstance(made, DriveUnderTest):
        dut = made
    elif isinstance(made, tuple) and len(made) in (2, 3):
        dut = DriveUnderTest(made[0], made[1], made[2] if len(made) == 3 else None)
    else:
        raise ConformanceConfigError(
            f"a drive factory must return a DriveUnderTest or (drive, clock[, inject_fault]), not {type(made)!r}")
    if not isinstance(dut.drive, Drive):
        raise ConformanceConfigError(f"{dut.drive!r} is not a servo_loop.drive.Drive")
    if dut.inject_fault is None and callable(getattr(dut.drive, "inject_fault", None)):
        dut.inject_fault = dut.drive.inject_fault
    if not hasattr(dut.clock, "sleep_until"):
        if not callable(dut.clock):
            raise ConformanceConfigError(f"clock {dut.clock!r} has neither sleep_until nor is a now_ns callable")
        dut.clock = _CallableClock(dut.clock)
    return dut


class _CallableClock:
    """A bare ``now_ns()`` callable as a (real-time) clock: ``sleep_until`` sleeps, then spins."""

    def __init__(self, fn):
        self.now_ns = fn

    def sleep_until(self, deadline_ns: int) -> int:
        while True:
            now = self.now_ns()
            if now >= deadline_ns:
                return now
            if deadline_ns - now > 300_000:
                time.sleep((deadline_ns - now - 200_000) * 1e-9)


class PreparingClock:
    """The real clock (``servo_loop.clock.RealClock``) naming each deadline to the drive while it waits for it.

    ``ServoLoop`` calls ``Drive.prepare(deadline)`` before it waits for a deadline more than
    ``PREPARE_MARGIN_NS`` away; a drive that does its sample's work there (a fieldbus drive
    sending its SYNC) is checked on this clock as the servo runs it.
    """

    def __init__(self, drive: Drive, spin_us: float | None = None):
        from servo_loop.clock import DEFAULT_SPIN_US, RealClock

        self._clock = RealClock(spin_us=DEFAULT_SPIN_US if spin_us is None else spin_us)
        self.drive = drive
        self.realtime = True
        self.max_late_ns = 0  # the latest wake-up past a deadline still ahead when asked for (a stall shows here)

    def now_ns(self) -> int:
        return self._clock.now_ns()

    def write_time_ns(self, k: int, wake_ns: int) -> int:
        return self._clock.write_time_ns(k, wake_ns)

    def sleep_until(self, deadline_ns: int) -> int:
        from servo_loop.drive import PREPARE_MARGIN_NS

        now = self._clock.now_ns()
        if deadline_ns - now > PREPARE_MARGIN_NS:
            self.drive.prepare(deadline_ns)
        wake = self._clock.sleep_until(deadline_ns)
        if deadline_ns > now:  # a deadline already past when asked for (after a long command) is no stall
            self.max_late_ns = max(self.max_late_ns, wake - deadline_ns)
        return wake


def request_factory(make: Callable[..., Any], options: Mapping[str, str] | None = None,
                    max_sample_age_ns: int = 0, run_dir: str | None = None) -> Callable[[], DriveUnderTest]:
    """A conformance factory from a servo drive factory ``make(request: DriveRequest) -> Drive``.

    Each drive is made for the default platform on the real clock (``PreparingClock``), with
    ``options`` as its ``--drive-option`` settings; ``max_sample_age_ns`` is how old its
    sample may be when read (0: latched at the read).
    """
    from servo_loop.drive import DriveRequest

    def factory() -> DriveUnderTest:
        drive = make(DriveRequest(params=default_params(), disturbance="none", realtime=True, run_dir=run_dir,
                                  options=dict(options or {})))
        if not isinstance(drive, Drive):
            raise ConformanceConfigError(f"{make!r} returned {type(drive).__name__}, not a servo_loop.drive.Drive")
        return DriveUnderTest(drive=drive, clock=PreparingClock(drive), max_sample_age_ns=max_sample_age_ns)

    factory.conformance_name = getattr(make, "__name__", "drive")
    return factory


def conformance_fixtures(specs: list[FactorySpec]):
    """The ``dut_spec``, ``make_dut`` and ``dut`` fixtures of the suite over ``specs`` (``spm drive-check``).

    The same fixtures as ``tests/unit/test_drive_conformance.py``'s; a module that assigns them
    and subclasses :class:`DriveConformance` is a conformance test module.
    """

    @pytest.fixture(params=specs, ids=[s.name for s in specs])
    def dut_spec(request):
        return request.param

    @pytest.fixture
    def make_dut(dut_spec, request):
        apply_known_deviations(request, dut_spec)
        made: list[Harness] = []

        def make() -> Harness:
            h = Harness(as_drive_under_test(call_factory(dut_spec.make)))
            made.append(h)
            return h

        yield make
        for h in made:
            h.close()

    @pytest.fixture
    def dut(make_dut) -> "Harness":
        return make_dut()

    return dut_spec, make_dut, dut


# ====================================================================== the registry
def simulated_drive() -> DriveUnderTest:
    """The built-in factory: :class:`hil.sim_drive.SimulatedDrive` over a default plant, virtual time."""
    from hil.plant import Plant
    from hil.sim_drive import SimulatedDrive
    from servo_loop.clock import VirtualClock

    drive = SimulatedDrive(Plant())
    return DriveUnderTest(drive=drive, clock=VirtualClock(start_ns=5_000_000_000), inject_fault=drive.inject_fault,
                          still_tolerance_counts=0)


# Known, reported deviations of the simulated drive (see the final report / test docstrings).
SIMULATED_KNOWN_DEVIATIONS: dict[str, str] = {}  # none left: the three reported were fixed in hil/

def canopen_twin() -> DriveUnderTest:
    """The built-in ``canopen-sim`` drive: the simulated drive behind the CANopen timing, virtual time, deterministic.

    Its clock names each deadline to the drive while it "waits" (``PreparingVirtualClock``, as
    ``ServoLoop`` does): the twin's SYNC goes out there. A sample is about a period old when read.
    """
    from servo_loop.drive import DriveRequest

    from .canopen_sim import PreparingVirtualClock, make_drive

    drive = make_drive(DriveRequest(params=default_params(), disturbance="none", realtime=False))
    return DriveUnderTest(drive=drive, clock=PreparingVirtualClock(drive, start_ns=5_000_000_000),
                          inject_fault=drive.inject_fault, still_tolerance_counts=0,
                          max_sample_age_ns=2 * drive.period_ns)


BUILTIN_FACTORIES: dict[str, FactorySpec] = {
    "simulated": FactorySpec("simulated", simulated_drive, SIMULATED_KNOWN_DEVIATIONS),
    "canopen-sim": FactorySpec("canopen-sim", canopen_twin),
}

#: The factories ``spm drive-check`` runs the suite over (its generated test module reads them).
DRIVE_CHECK_SPECS: list[FactorySpec] = []


def register_factory(name: str, make: Callable[[], Any], known_deviations: Mapping[str, str] | None = None) -> None:
    """Add a factory to the built-in registry (for a project that vendors its drive)."""
    BUILTIN_FACTORIES[name] = FactorySpec(name, make, dict(known_deviations or {}))


def _import_attr(spec: str):
    mod_name, sep, attr = spec.partition(":")
    if not sep or not mod_name or not attr:
        raise ConformanceConfigError(f"{ENV_VAR} entry {spec!r}: expected module:callable (e.g. mydrive:make)")
    try:
        module = importlib.import_module(mod_name)
    except ModuleNotFoundError as e:
        # ``pytest`` (unlike ``python -m pytest``) does not put the working directory on sys.path
        cwd = os.getcwd()
        if e.name is None or not mod_name.startswith(e.name) or cwd in sys.path:
            raise ConformanceConfigError(f"{ENV_VAR} entry {spec!r}: cannot import {mod_name!r}: {e}") from e
        sys.path.insert(0, cwd)
        try:
            module = importlib.import_module(mod_name)
        except ModuleNotFoundError as e2:
            raise ConformanceConfigError(f"{ENV_VAR} entry {spec!r}: cannot import {mod_name!r}: {e2}") from e2
    obj = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError as e:
            raise ConformanceConfigError(f"{ENV_VAR} entry {spec!r}: {mod_name} has no attribute {attr!r}") from e
    if not callable(obj):
        raise ConformanceConfigError(f"{ENV_VAR} entry {spec!r}: {attr!r} is not callable")
    return obj


def factories_from_env(environ: Mapping[str, str] | None = None) -> list[FactorySpec]:
    """The factories ``SPM_DRIVE_FACTORY`` names (comma-separated ``module:callable``)."""
    raw = (os.environ if environ is None else environ).get(ENV_VAR, "")
    specs = []
    for item in raw.split(","):
        item = item.strip()
        if not item:
            continue
        fn = _import_attr(item)
        specs.append(FactorySpec(getattr(fn, "conformance_name", item), fn,
                                 dict(getattr(fn, "known_deviations", {}) or {})))
    return specs


def all_factories(environ: Mapping[str, str] | None = None) -> list[FactorySpec]:
    specs = list(BUILTIN_FACTORIES.values()) + factories_from_env(environ)
    names = [s.name for s in specs]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ConformanceConfigError(f"drive factory names must be unique: {sorted(dup)}")
    return specs


def case_key(node) -> str:
    """``test_name`` or ``test_name[p1-p2]``: what ``known_deviations`` patterns match."""
    params = getattr(getattr(node, "callspec", None), "params", {}) or {}
    rest = []
    for k, v in params.items():
        if k == "dut_spec":
            continue
        rest.append(v.name if isinstance(v, enum.Enum) else str(v))
    name = getattr(node, "originalname", None) or node.name
    return f"{name}[{'-'.join(rest)}]" if rest else name


def apply_known_deviations(request, spec: FactorySpec) -> None:
    key = case_key(request.node)
    for pattern, reason in spec.known_deviations.items():
        # ``*`` and ``?`` are wildcards; brackets are literal (they delimit the parameters)
        if key == pattern or fnmatch.fnmatchcase(key, pattern.replace("[", "[[]")):
            request.applymarker(pytest.mark.xfail(strict=True, reason=f"known deviation of {spec.name}: {reason}"))
            return


# ====================================================================== the harness
class Harness:
    """Drives one :class:`DriveUnderTest` the way the servo loop does: one period at a time."""

    def __init__(self, dut: DriveUnderTest):
        self.dut = dut
        self.drive = dut.drive
        self.clock = dut.clock
        self.period = int(dut.period_ns)
        self.model = PlatformModel(dut.params)
        self.hold = (np.asarray(dut.hold_force_n, dtype=float) if dut.hold_force_n is not None
                     else self.model.static_forces(self.model.home))
        self.sample = EncoderSample()
        self.now = int(self.clock.now_ns())
        self.read_status = 0
        self.closed = False
        self.trace: list[tuple[np.ndarray, int]] | None = None  # (counts, sample time) of each read, when tracing
        self.first_write_ns: int | None = None  # the first write since start_trace

    # ------------------------------------------------------------ derived quantities
    @property
    def mpc(self) -> float:
        return float(self.drive.metres_per_count)

    @property
    def peak(self) -> float:
        return float(self.drive.peak_force_n)

    def counts(self) -> np.ndarray:
        return self.sample.counts.copy()

    # ------------------------------------------------------------ time and per-tick calls
    def step(self, n: int = 1) -> int:
        for _ in range(n):
            self.now = int(self.clock.sleep_until(self.now + self.period))
        return self.now

    def read(self) -> int:
        self.read_status = self.drive.read(self.now, self.sample)
        if self.trace is not None:
            self.trace.append((self.sample.counts.copy(), int(self.sample.sample_time_ns)))
        return self.read_status

    def write(self, force) -> int:
        if self.trace is not None and self.first_write_ns is None:
            self.first_write_ns = self.now
        return self.drive.write(np.asarray(force, dtype=float), self.now)

    def tick(self, force=None) -> tuple[int, int | None]:
        """Next period: read, then write ``force`` (if given)."""
        self.step()
        rs = self.read()
        ws = None if force is None else self.write(force)
        return rs, ws

    def run(self, force, n_ticks: int, until: Callable[["Harness"], bool] | None = None):
        """``n_ticks`` ticks writing ``force`` (an array or ``f(h, i) -> array``): (read, write) statuses."""
        out = []
        for i in range(n_ticks):
            f = force(self, i) if callable(force) else force
            out.append(self.tick(f))
            if until is not None and until(self):
                break
        return out

    # ------------------------------------------------------------ state machine
    def command(self, cmd: DriveCommand) -> Status:
        return self.drive.command(cmd, self.now)

    def open(self) -> Status:
        st = self.drive.open(self.now)
        self.read()
        return st

    def enable(self, settle_ticks: int = 5) -> None:
        """Enable and hold the static forces for a few ticks (brakes released, at rest)."""
        st = self.drive.enable(self.now)
        assert not st & Status.REFUSED, f"enable refused from {self.drive.state.name}: {Status(int(st))!r}"
        assert self.drive.state == S.OPERATION_ENABLED
        self.run(self.hold, settle_ticks)

    def goto(self, state: DriveState) -> None:
        """From just after ``open``, reach ``state`` by commands (QUICK_STOP_ACTIVE: from rest)."""
        assert self.drive.state == S.SWITCH_ON_DISABLED
        path = {
            S.SWITCH_ON_DISABLED: (),
            S.READY_TO_SWITCH_ON: (C.SHUTDOWN,),
            S.SWITCHED_ON: (C.SHUTDOWN, C.SWITCH_ON),
        }
        if state in path:
            for cmd in path[state]:
                st = self.command(cmd)
                assert not st & Status.REFUSED, f"{cmd.name} refused on the way to {state.name}"
        elif state == S.OPERATION_ENABLED:
            self.enable()
        elif state == S.QUICK_STOP_ACTIVE:
            self.enable()
            st = self.command(C.QUICK_STOP)
            assert not st & Status.REFUSED
            if self.drive.state != S.QUICK_STOP_ACTIVE:
                pytest.skip(f"{self.drive.name} left QUICK_STOP_ACTIVE at once (at rest); the row cannot be tested")
        else:
            raise ValueError(state)
        assert self.drive.state == state

    def fault(self) -> None:
        """Provoke a fault through the factory's hook and wait (<= 100 ms) for the FAULT state."""
        if self.dut.inject_fault is None:
            pytest.skip(f"{self.drive.name}: the factory provides no inject_fault hook")
        self.dut.inject_fault(self.now)
        for _ in range(100):
            if self.drive.state == S.FAULT:
                break
            self.tick()
        assert self.drive.state == S.FAULT, f"no FAULT within 100 ms of the injected fault ({self.drive.state.name})"

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.drive.close(self.now)
            if self.dut.teardown is not None:
                self.dut.teardown()

    def settle(self, max_ticks: int = 400, gain_nspm: float = 3000.0) -> bool:
        """Bring moving legs to rest before the test ends (kind to real rigs: no braking at speed).

        A joint-space damper on the counts, ``hold - gain * leg_rate``, limited to half the peak
        force; returns True when every leg has stayed below 5 mm/s for 20 ms.
        """
        if self.drive.state != S.OPERATION_ENABLED:
            return False
        dt = self.period * 1e-9
        prev = self.counts()
        quiet = 0
        for _ in range(max_ticks):
            self.step()
            self.read()
            c = self.counts()
            v = (c - prev) * self.mpc / dt
            prev = c
            self.write(np.clip(self.hold - gain_nspm * v, -0.5 * self.peak, 0.5 * self.peak))
            quiet = quiet + 1 if np.abs(v).max() < 0.005 else 0
            if quiet * self.period >= 20_000_000:
                return True
        return False

    # ------------------------------------------------------------ motion measurement
    def leg_speeds(self, counts_history: list[np.ndarray], window: int, times_ns: list[int] | None = None) -> np.ndarray:
        """Max leg speed (m/s) over each ``window`` reads of a counts history.

        ``times_ns``: the samples' times; the speed is then the count change over the time between
        the samples, as a drive on a real clock needs (a tick lasts a period only on a virtual one,
        and a stale read repeats the previous sample). Without them, or where two samples have
        the same time, each read counts one period.
        """
        c = np.asarray(counts_history, dtype=np.int64)
        d = np.abs(c[window::window] - c[:-window:window]) if len(c) > window else np.zeros((0, N_AXES))
        if not len(d):
            return np.zeros(0)
        nominal = window * self.period * 1e-9
        if times_ns is None:
            return d.max(axis=1) * self.mpc / nominal
        t = np.asarray(times_ns, dtype=np.int64)
        dt = (t[window::window] - t[:-window:window])[:len(d)] * 1e-9
        return d.max(axis=1) * self.mpc / np.where(dt > 0, dt, nominal)

    def start_trace(self) -> None:
        """Keep (counts, sample time) of every read, and the first write's time, from now on (see :meth:`acceleration`)."""
        self.trace = [(self.counts(), int(self.sample.sample_time_ns))]
        self.first_write_ns = None

    def acceleration(self) -> tuple[np.ndarray, float]:
        """Each leg's acceleration (m/s^2) under the force written since :meth:`start_trace`; and the samples' span (s).

        A least-squares fit of ``x = c0 + c1 t + a t^2 / 2`` to the samples taken at or after the
        first write (each sample time once: a stale read repeats one), on their own times: what a
        constant force does, however long the ticks took and wherever between the write and the
        next sample the drive applied it (the fit's free linear term takes that up).
        """
        assert self.trace and self.first_write_ns is not None, "start_trace() and a write first"
        from_ns = self.first_write_ns
        seen: dict[int, np.ndarray] = {}
        for c, t in self.trace:
            if t >= from_ns:
                seen.setdefault(t, c)
        ts = np.array(sorted(seen), dtype=np.int64)
        assert len(ts) >= 4, f"only {len(ts)} distinct samples after the force was written"
        x = np.array([seen[t] for t in ts], dtype=float) * self.mpc
        tt = (ts - ts[0]) * 1e-9
        basis = np.column_stack([np.ones_like(tt), tt, 0.5 * tt * tt])
        coef, *_ = np.linalg.lstsq(basis, x - x[0], rcond=None)
        return coef[2], float(tt[-1])

    def count_tolerance_mps2(self, span_s: float, counts: float = 2.0) -> float:
        """The acceleration that moves ``counts`` counts in ``span_s`` from rest: the fit's quantisation slack."""
        return 2.0 * counts * self.mpc / (span_s * span_s)


def _name(v) -> str:
    return v.name


def _bits(st) -> str:
    return repr(Status(int(st)))


# ====================================================================== the suite
class DriveConformance:
    """The generic conformance tests; a test module provides the ``dut`` and ``make_dut`` fixtures.

    ``make_dut()`` returns a fresh, not yet opened :class:`Harness` (the fixture closes it);
    ``dut`` is one of them.
    """

    # ------------------------------------------------------------------ attributes
    def test_declares_units_and_limits(self, dut):
        d = dut.drive
        act = dut.dut.params.actuator
        assert isinstance(d.name, str) and d.name
        assert math.isfinite(d.metres_per_count) and d.metres_per_count > 0
        # the paper's actuator: 25 mm lead, 3000-pulse encoder decoded x4 -> 0.025 / 12000 m per count
        assert d.metres_per_count == pytest.approx(act.screw_lead_m / (act.encoder_pulses_per_rev * act.quadrature),
                                                   rel=1e-12)
        assert math.isfinite(d.peak_force_n) and 0 < d.peak_force_n <= act.peak_force_n

    # ------------------------------------------------------------------ power-up
    @pytest.mark.parametrize("how", ["fresh", "reopened_after_close", "reopened_while_enabled"])
    def test_open_ends_in_switch_on_disabled(self, dut, how):
        if how == "reopened_after_close":
            dut.open()
            dut.enable()
            dut.drive.close(dut.now)
            dut.step()
        elif how == "reopened_while_enabled":
            dut.open()
            dut.enable()
            dut.step()
        st = dut.drive.open(dut.now)
        assert not st & (Status.REFUSED | Status.FAULT | Status.COMM_ERROR), _bits(st)
        assert dut.drive.state == S.SWITCH_ON_DISABLED, f"after open ({how}): {dut.drive.state.name}"
        assert dut.drive.fault_code == FaultCode.NONE
        assert dut.drive.status_word() == int(S.SWITCH_ON_DISABLED)
        rs = dut.read()
        assert type(rs) is int and not rs & (Status.FAULT | Status.QUICK_STOP | Status.COMM_ERROR), _bits(rs)

    def test_enable_walks_shutdown_switch_on_enable_operation(self, dut):
        dut.open()
        for cmd, expected in ((C.SHUTDOWN, S.READY_TO_SWITCH_ON), (C.SWITCH_ON, S.SWITCHED_ON),
                              (C.ENABLE_OPERATION, S.OPERATION_ENABLED)):
            st = dut.command(cmd)
            assert not st & Status.REFUSED, f"{cmd.name}: {_bits(st)}"
            assert dut.drive.state == expected, f"after {cmd.name}: {dut.drive.state.name}"
        assert not dut.write(dut.hold) & Status.NOT_ENABLED

    @pytest.mark.parametrize("start", [S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON], ids=_name)
    def test_enable_sequence_reaches_operation_enabled(self, dut, start):
        dut.open()
        dut.goto(start)
        st = dut.drive.enable(dut.now)
        assert not st & (Status.REFUSED | Status.FAULT), _bits(st)
        assert dut.drive.state == S.OPERATION_ENABLED
        dut.step()
        assert dut.read() == 0
        ws = dut.write(dut.hold)
        assert type(ws) is int and not ws & _BAD_FOR_MOTION, _bits(ws)

    @pytest.mark.parametrize("cmd", list(DriveCommand), ids=_name)
    @pytest.mark.parametrize("state", COMMAND_REACHABLE_STATES, ids=_name)
    def test_transition_matrix(self, dut, state, cmd):
        dut.open()
        dut.goto(state)
        st = dut.command(cmd)
        expected = EXPECTED_TRANSITIONS.get((state, cmd))
        if expected is None:
            assert st & Status.REFUSED, f"{cmd.name} from {state.name} must be refused: {_bits(st)}"
            assert dut.drive.state == state, f"a refused {cmd.name} moved {state.name} to {dut.drive.state.name}"
        else:
            assert not st & Status.REFUSED, f"{cmd.name} from {state.name} must be allowed: {_bits(st)}"
            assert dut.drive.state == expected, f"{cmd.name} from {state.name}: {dut.drive.state.name}"
        assert dut.drive.fault_code == FaultCode.NONE

    # ------------------------------------------------------------------ no motion unless enabled
    @pytest.mark.parametrize("how", ["switch_on_disabled", "ready_to_switch_on", "switched_on",
                                     "after_disable", "after_disable_operation", "after_shutdown"])
    def test_write_refused_and_platform_held_when_not_enabled(self, dut, how):
        dut.open()
        if how in ("switch_on_disabled", "ready_to_switch_on", "switched_on"):
            dut.goto(DriveState[how.upper()])
        else:
            dut.enable(settle_ticks=20)
            if how == "after_disable":
                st = dut.drive.disable(dut.now)
            else:
                st = dut.command(C.DISABLE_OPERATION if how == "after_disable_operation" else C.SHUTDOWN)
            assert not st & Status.REFUSED
        state = dut.drive.state
        assert state in DISABLED_STATES
        dut.step()
        dut.read()
        c0 = dut.counts()
        big = 0.9 * dut.peak
        # 200 ms of large forces, both ways, and beyond the peak
        statuses = dut.run(lambda h, i: np.full(N_AXES, big if i < 100 else -big) * (2.0 if i % 7 == 0 else 1.0), 200)
        for k, (rs, ws) in enumerate(statuses):
            assert type(ws) is int and ws & Status.NOT_ENABLED, f"tick {k}: write in {state.name}: {_bits(ws)}"
            assert not rs & Status.FAULT, f"tick {k}: {_bits(rs)}"
        assert dut.drive.state == state
        moved = np.abs(dut.counts() - c0).max()
        assert moved <= dut.dut.still_tolerance_counts, f"the platform moved {moved} counts in {state.name}"

    # ------------------------------------------------------------------ motion when enabled
    @pytest.mark.parametrize("direction", ["extend", "retract"])
    def test_force_above_static_load_extends_below_retracts(self, dut, direction):
        sign = 1.0 if direction == "extend" else -1.0
        dut.open()
        dut.enable()
        c0 = dut.counts()
        statuses = dut.run(dut.hold + sign * 100.0, 40)
        for k, (rs, ws) in enumerate(statuses):
            assert not ws & _BAD_FOR_MOTION, f"tick {k}: {_bits(ws)}"
            assert not rs & (Status.FAULT | Status.QUICK_STOP), f"tick {k}: {_bits(rs)}"
        d = (dut.counts() - c0) * sign
        dut.settle()
        # about 3 mm in 40 ms; demand at least 0.1 mm on every leg, all in the commanded direction
        assert np.all(d > 0.1e-3 / dut.mpc), f"count change {d * sign} for a force {sign * 100:+.0f} N off the load"

    # ------------------------------------------------------------------ force limits
    @pytest.mark.parametrize("direction", ["extend", "retract"])
    def test_force_above_peak_is_limited_and_accelerates_no_faster(self, make_dut, direction):
        """Above the peak force the command is clipped to it: the legs accelerate as at the peak, not faster, not less.

        Compared by each run's fitted acceleration on its samples' own times (``Harness.acceleration``):
        on a real clock the ten ticks of two runs do not last equally long.
        """
        sign = 1.0 if direction == "extend" else -1.0
        accel, spans = {}, {}
        for label, scale in (("peak", 1.0), ("above", 1.5), ("huge", 1e6)):
            h = make_dut()
            h.open()
            h.enable()
            h.start_trace()
            statuses = h.run(np.full(N_AXES, sign * scale * h.peak), 10)
            for k, (_, ws) in enumerate(statuses):
                assert not ws & (Status.NOT_ENABLED | Status.NON_FINITE | Status.FAULT), f"{label} tick {k}: {_bits(ws)}"
                if scale > 1.0:
                    assert ws & Status.LIMITED, f"{label} tick {k}: {sign * scale * h.peak:.0f} N: {_bits(ws)}"
                else:
                    assert not ws & Status.LIMITED, f"exactly the peak force is not limited: {_bits(ws)}"
            a, spans[label] = h.acceleration()
            accel[label] = a * sign
            h.settle()
            h.close()
        # 2% of the peak's acceleration, or what 2 counts of quantisation make of it over the run
        tol = max(h.count_tolerance_mps2(spans["peak"]), 0.02 * np.abs(accel["peak"]).max())
        assert np.all(accel["peak"] > 0), f"no acceleration at the peak force: {accel['peak']} m/s^2"
        for label in ("above", "huge"):
            assert np.all(accel[label] <= accel["peak"] + tol), \
                f"{label}: {np.round(accel[label], 2)} vs peak {np.round(accel['peak'], 2)} m/s^2"
            assert np.all(accel[label] >= accel["peak"] - tol), \
                f"{label}: clipped, not dropped: {np.round(accel[label], 2)} vs peak {np.round(accel['peak'], 2)} m/s^2"

    def test_limited_is_per_axis(self, dut):
        dut.open()
        dut.enable()
        p = dut.peak
        for j in range(N_AXES):
            for sgn in (1.0, -1.0):
                f = dut.hold.copy()
                f[j] = sgn * p
                assert not dut.write(f) & Status.LIMITED, f"axis {j} at exactly {sgn * p:+.0f} N"
                f[j] = sgn * (p + 1.0)
                assert dut.write(f) & Status.LIMITED, f"axis {j} at {sgn * (p + 1):+.0f} N"
        assert not dut.write(dut.hold) & Status.LIMITED

    # ------------------------------------------------------------------ non-finite commands
    @pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "all_nan"])
    def test_non_finite_command_is_refused_and_previous_kept(self, make_dut, bad):
        bad_cmd = {"nan": lambda f: _put(f, 0, np.nan), "inf": lambda f: _put(f, 3, np.inf),
                   "-inf": lambda f: _put(f, 5, -np.inf), "all_nan": lambda f: np.full(N_AXES, np.nan)}[bad]
        runs, accel, spans = [], [], []
        for with_bad in (False, True):
            h = make_dut()
            h.open()
            h.enable()
            c0 = h.counts()
            h.start_trace()
            good = h.hold + 60.0
            h.run(good, 10)
            for k in range(20):
                _, ws = h.tick(bad_cmd(good.copy()) if with_bad else good)
                if with_bad:
                    assert type(ws) is int and ws & Status.NON_FINITE, f"tick {k}: {_bits(ws)}"
                    assert not ws & Status.NOT_ENABLED, _bits(ws)
            assert h.drive.state == S.OPERATION_ENABLED
            runs.append(h.counts() - c0)
            a, span = h.acceleration()  # the held good command's, on the samples' own times
            accel.append(a)
            spans.append(span)
            h.settle()
            h.close()
        clean, dirty = runs
        assert np.all(clean > 0.1e-3 / h.mpc), f"the valid command did not move the legs: {clean} counts"
        # 2% of the clean run's acceleration, or what 2 counts of quantisation make of it over the run
        tol = max(h.count_tolerance_mps2(spans[0]), 0.02 * np.abs(accel[0]).max())
        assert np.all(np.abs(accel[1] - accel[0]) <= tol), \
            f"with {bad}: {np.round(accel[1], 3)} vs clean {np.round(accel[0], 3)} m/s^2 ({dirty} vs {clean} counts)"

    # ------------------------------------------------------------------ faults
    @pytest.mark.parametrize("from_state", [S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED, S.SWITCHED_ON], ids=_name)
    def test_fault_latches_with_code_and_blocks_motion(self, dut, from_state):
        dut.open()
        dut.goto(from_state)
        dut.fault()
        code = dut.drive.fault_code
        assert code != FaultCode.NONE
        assert dut.drive.status_word() == int(S.FAULT) | int(code) << 8
        c0 = dut.counts()
        statuses = dut.run(lambda h, i: np.full(N_AXES, 0.9 * h.peak if i % 2 else -0.9 * h.peak), 200)
        for k, (rs, ws) in enumerate(statuses):
            assert rs & Status.FAULT, f"tick {k}: read in FAULT: {_bits(rs)}"
            assert ws & Status.FAULT and ws & Status.NOT_ENABLED, f"tick {k}: write in FAULT: {_bits(ws)}"
        assert dut.drive.state == S.FAULT and dut.drive.fault_code == code  # latched: no auto-recovery
        assert np.abs(dut.counts() - c0).max() <= dut.dut.still_tolerance_counts

    def test_fault_refuses_everything_but_fault_reset(self, dut):
        dut.open()
        dut.enable()
        dut.fault()
        code = dut.drive.fault_code
        st = dut.drive.enable(dut.now)
        assert st & Status.REFUSED, f"enable from FAULT: {_bits(st)}"
        assert dut.drive.state == S.FAULT
        dut.drive.disable(dut.now)
        assert dut.drive.state == S.FAULT, "disable() must not leave FAULT"
        for cmd in DriveCommand:
            if cmd == C.FAULT_RESET:
                continue
            st = dut.command(cmd)
            assert st & Status.REFUSED and st & Status.FAULT, f"{cmd.name} in FAULT: {_bits(st)}"
            assert dut.drive.state == S.FAULT and dut.drive.fault_code == code
        dut.tick(dut.hold)
        st = dut.drive.fault_reset(dut.now)
        assert not st & Status.REFUSED, _bits(st)
        assert dut.drive.state == S.SWITCH_ON_DISABLED
        assert dut.drive.fault_code == FaultCode.NONE
        assert dut.drive.status_word() == int(S.SWITCH_ON_DISABLED)
        # and the drive is usable again, but from the start of the sequence
        rs, ws = dut.tick(dut.hold)
        assert not rs & Status.FAULT and ws & Status.NOT_ENABLED
        dut.enable()
        assert dut.drive.state == S.OPERATION_ENABLED

    def test_fault_reset_outside_fault_is_refused(self, dut):
        dut.open()
        st = dut.drive.fault_reset(dut.now)
        assert st & Status.REFUSED and dut.drive.state == S.SWITCH_ON_DISABLED

    # ------------------------------------------------------------------ quick stop
    @pytest.mark.parametrize("lead_in", ["coasting", "at_rest", "accelerating", "before_first_write"])
    def test_quick_stop_comes_to_rest_and_disables(self, dut, lead_in):
        """From OPERATION_ENABLED: QUICK_STOP_ACTIVE, decelerate to rest, SWITCH_ON_DISABLED by itself, held.

        ``coasting``: legs rising at ~0.17 m/s, last command the static load; ``at_rest``: held
        still; ``accelerating``: the last command is 60 N above the load (the drive must ignore
        it); ``before_first_write``: enabled, nothing written yet.
        """
        dut.open()
        if lead_in == "before_first_write":
            assert not dut.drive.enable(dut.now) & Status.REFUSED
        else:
            dut.enable()
            if lead_in == "coasting":
                dut.run(dut.hold + 80.0, 50)
                dut.tick(dut.hold)
            elif lead_in == "accelerating":
                dut.run(dut.hold + 60.0, 60)
        last = {"coasting": dut.hold, "at_rest": dut.hold, "accelerating": dut.hold + 60.0,
                "before_first_write": None}[lead_in]
        hist = [dut.counts()]
        times = [dut.sample.sample_time_ns]
        dut.tick(last)
        hist.append(dut.counts())
        times.append(dut.sample.sample_time_ns)
        st = dut.drive.quick_stop(dut.now)
        assert not st & Status.REFUSED, _bits(st)
        assert dut.drive.state == S.QUICK_STOP_ACTIVE or dut.drive.state == S.SWITCH_ON_DISABLED
        n_max = 2_000_000_000 // dut.period
        done_at = None
        for k in range(n_max):
            rs, ws = dut.tick(dut.hold)
            hist.append(dut.counts())
            times.append(dut.sample.sample_time_ns)
            st = dut.drive.state
            if st == S.QUICK_STOP_ACTIVE:
                assert rs & Status.QUICK_STOP, f"tick {k}: read in QUICK_STOP_ACTIVE: {_bits(rs)}"
                assert ws & Status.NOT_ENABLED, f"tick {k}: a write in QUICK_STOP_ACTIVE must not apply: {_bits(ws)}"
            else:
                assert st == S.SWITCH_ON_DISABLED, f"tick {k}: the quick stop ended in {st.name}"
                done_at = k
                break
        window = max(1, min(10_000_000 // dut.period, len(hist) - 1))  # 10 ms (or the whole stop)
        speeds = dut.leg_speeds(hist, window, times)  # on the samples' own times: ticks are a period only virtually
        v0 = dut.leg_speeds(hist[:2], 1, times[:2])[0] if len(hist) >= 2 else 0.0
        assert done_at is not None, (f"still in QUICK_STOP_ACTIVE after 2 s; leg speeds (mm/s, 10 ms windows) "
                                     f"at the end {np.round(speeds[-5:] * 1e3, 1)}")
        # decelerates: never faster than at the start (plus one count per window of quantisation)
        slack = 2 * dut.mpc / (window * dut.period * 1e-9) + 0.005
        assert speeds.max() <= v0 * 1.05 + slack, (f"sped up during the quick stop: start {v0 * 1e3:.1f} mm/s, "
                                                   f"max {speeds.max() * 1e3:.1f} mm/s")
        # monotonically-ish: each window no faster than the previous one plus the slack
        assert np.all(np.diff(speeds) <= slack), f"speed profile (mm/s) {np.round(speeds * 1e3, 1)}"
        # and held afterwards: brakes on, writes refused, the platform still for 200 ms
        dut.step()
        dut.read()
        c0 = dut.counts()
        for rs, ws in dut.run(np.full(N_AXES, 0.9 * dut.peak), 200):
            assert ws & Status.NOT_ENABLED and not rs & Status.QUICK_STOP
        assert dut.drive.state == S.SWITCH_ON_DISABLED
        assert np.abs(dut.counts() - c0).max() <= dut.dut.still_tolerance_counts

    # ------------------------------------------------------------------ units
    def test_position_is_counts_times_metres_per_count(self, dut):
        dut.open()
        dut.enable()
        q = dut.mpc
        off = np.broadcast_to(np.asarray(dut.dut.counts_offset_m, dtype=float), (N_AXES,))
        offsets = []

        def check(h):
            c = h.sample.counts.astype(float)
            r = h.sample.position_m - c * q - off
            # within one count: (counts + 1/2) q reports the centre of the count, counts * q its edge
            assert np.all(np.abs(r) <= q * (1 + 1e-6)), f"position - counts * q = {r / q} counts"
            offsets.append(r.copy())

        check(dut)
        for force in (dut.hold + 80.0, dut.hold - 80.0):
            for _ in range(30):
                dut.tick(force)
                check(dut)
        dut.settle()
        offsets = np.asarray(offsets)
        # the same convention on every read (a constant fraction of a count)
        assert np.ptp(offsets, axis=0).max() <= 1e-6 * q + 1e-12

    def test_home_positions_are_the_home_leg_lengths(self, dut):
        if not dut.dut.starts_at_home:
            pytest.skip("the factory does not start the platform at home")
        dut.open()
        home = dut.model.ik(dut.model.home).lengths_m
        err = dut.sample.position_m - home
        assert np.all(np.abs(err) <= dut.mpc * (1 + 1e-6)), f"{err / dut.mpc} counts from the home leg lengths"

    # ------------------------------------------------------------------ timestamps
    def test_sample_time_is_the_read_time_and_increases(self, dut):
        dut.open()
        dut.enable()
        last = dut.sample.sample_time_ns
        age = dut.dut.max_sample_age_ns
        steps = [1, 1, 2, 1, 3, 1, 1, 5, 1, 1] * 4
        for k, n in enumerate(steps):
            dut.step(n)
            rs = dut.read()
            t = dut.sample.sample_time_ns
            assert type(rs) is int and not rs & Status.STALE_SAMPLE, f"read {k}: {_bits(rs)}"
            assert isinstance(t, (int, np.integer))
            assert dut.now - age <= t <= dut.now, f"read {k} at {dut.now}: sample time {t}"
            assert t > last, f"read {k}: sample time {t} did not advance past {last}"
            last = t
            dut.write(dut.hold)

    def test_repeated_read_at_the_same_time_is_stale(self, dut):
        dut.open()
        dut.enable()
        dut.step()
        assert not dut.read() & Status.STALE_SAMPLE
        t = dut.sample.sample_time_ns
        rs = dut.read()
        assert type(rs) is int and rs & Status.STALE_SAMPLE, _bits(rs)
        assert dut.sample.sample_time_ns <= t, "a stale read must not advance the sample time"
        dut.write(dut.hold)
        dut.step()
        assert not dut.read() & Status.STALE_SAMPLE
        assert dut.sample.sample_time_ns > t

    def test_prepare_never_raises_and_the_read_after_it_is_the_reads_own(self, dut):
        # the loop names its next deadline while it waits (Drive.prepare); the read that follows,
        # on time or late, is a fresh sample taken at that read, whatever the drive did ahead of it
        dut.open()
        dut.enable()
        age = dut.dut.max_sample_age_ns
        last = dut.sample.sample_time_ns
        for k, late in enumerate([0, 0, 1, 0, 3, 0, 2, 0] * 3):  # periods of lateness past the named deadline
            assert dut.drive.prepare(dut.now + dut.period) is None
            dut.step(1 + late)
            rs = dut.read()
            t = dut.sample.sample_time_ns
            assert type(rs) is int and not rs & Status.STALE_SAMPLE, f"read {k}: {_bits(rs)}"
            assert dut.now - age <= t <= dut.now and t > last, f"read {k} at {dut.now}: sample time {t}"
            last = t
            dut.write(dut.hold)
        # an instant already past, or the present one, is no error either
        assert dut.drive.prepare(dut.now - dut.period) is None
        assert dut.drive.prepare(dut.now) is None
        assert not dut.tick(dut.hold)[0] & Status.STALE_SAMPLE

    # ------------------------------------------------------------------ robustness of per-tick calls
    def test_per_tick_calls_return_int_and_never_raise(self, dut):
        dut.open()
        bad = [np.full(N_AXES, np.nan), np.full(N_AXES, np.inf), np.full(N_AXES, -np.inf), np.full(N_AXES, 1e300),
               np.zeros(N_AXES)]
        for state in (S.SWITCH_ON_DISABLED, S.OPERATION_ENABLED):
            if state == S.OPERATION_ENABLED:
                dut.enable()
            for f in bad:
                dut.step()
                rs = dut.read()
                ws = dut.write(f)
                assert type(rs) is int and type(ws) is int, (type(rs), type(ws))
        # a clock that steps back (a glitch) must not raise either
        t = dut.now
        assert type(dut.drive.read(t - dut.period, dut.sample)) is int
        assert type(dut.drive.write(dut.hold, t - dut.period)) is int
        assert type(dut.drive.write(dut.hold, t)) is int

    # ------------------------------------------------------------------ close
    @pytest.mark.parametrize("from_state", ["never_opened", "switch_on_disabled", "operation_enabled", "moving",
                                            "quick_stop_active", "fault"])
    def test_close_is_idempotent_and_leaves_the_drive_disabled(self, dut, from_state):
        if from_state != "never_opened":
            dut.open()
        if from_state in ("operation_enabled", "moving", "quick_stop_active", "fault"):
            dut.enable()
        if from_state == "moving":
            dut.run(dut.hold + 80.0, 30)
        elif from_state == "quick_stop_active":
            dut.run(dut.hold + 80.0, 30)
            dut.tick(dut.hold)
            dut.drive.quick_stop(dut.now)
        elif from_state == "fault":
            dut.fault()
        dut.step()
        assert dut.drive.close(dut.now) is None
        state = dut.drive.state
        assert state in DISABLED_STATES + (S.FAULT,), f"close left {state.name}"
        dut.step()
        dut.drive.close(dut.now)  # twice: no error
        assert dut.drive.state == state
        ws = dut.drive.write(np.full(N_AXES, 0.9 * dut.peak), dut.now)
        assert type(ws) is int and ws & Status.NOT_ENABLED, f"write after close: {_bits(ws)}"


def _put(f: np.ndarray, j: int, v: float) -> np.ndarray:
    f[j] = v
    return f


# re-exported for test modules
__all__ = [
    "BUILTIN_FACTORIES", "COMMAND_REACHABLE_STATES", "ConformanceConfigError", "DriveConformance", "DriveUnderTest",
    "ENV_VAR", "EXPECTED_TRANSITIONS", "FactorySpec", "Harness", "SIMULATED_KNOWN_DEVIATIONS", "all_factories",
    "apply_known_deviations", "as_drive_under_test", "call_factory", "case_key", "conformance_fixtures",
    "factories_from_env", "PreparingClock", "register_factory", "request_factory", "simulated_drive",
]
