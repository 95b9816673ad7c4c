"""``spm drive-check`` (the drive conformance suite against any factory) and ``spm drive-node`` (the CANopen node)."""

from __future__ import annotations

import sys

from ..args import add_json
from ..run_args import _number

#: What ``spm drive-check --drive NAME`` runs: each built-in drive's conformance factory.
CONFORMANCE = {"simulated": "hil.conformance:simulated_drive", "canopen": "hil.canopen_factory:conformance_node",
               "canopen-sim": "hil.conformance:canopen_twin"}

SUITE_MODULE = '''"""spm drive-check's conformance module (generated): the suite of hil.conformance over one factory."""
import hil.conformance as _c
dut_spec, make_dut, dut = _c.conformance_fixtures(_c.DRIVE_CHECK_SPECS)


class TestDriveConformance(_c.DriveConformance):
    pass
'''


class _Collect:
    """A pytest plugin keeping one result per conformance test of the factory under check."""

    def __init__(self):
        self.checks: list[dict] = []

    def pytest_runtest_logreport(self, report):
        if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
            name = report.nodeid.split("::")[-1]
            ok = report.outcome == "passed" or (report.outcome == "skipped" and report.when == "setup")
            detail = ""
            if report.outcome == "failed":
                text = str(report.longrepr).strip().splitlines()
                errs = [ln for ln in text if ln.startswith("E ")]
                detail = (errs[0][1:].strip() if errs else (text[-1] if text else "failed"))[:300]
            elif report.outcome == "skipped":
                detail = "skipped: " + str(report.longrepr[-1] if isinstance(report.longrepr, tuple) else "")[:200]
            self.checks.append({"name": name, "ok": ok, "detail": detail})


def conformance_spec(drive: str, options: dict, max_sample_age_us: float = 0.0):
    """The ``FactorySpec`` that ``--drive`` names, with the drive options applied; OptionError if it cannot be used.

    ``NAME``: a built-in drive's conformance factory (:data:`CONFORMANCE`). ``module:callable``:
    either a conformance factory (no required argument: it returns a ``DriveUnderTest``, a
    ``(drive, clock[, inject_fault])`` tuple or a ``Drive``) or a servo drive factory
    (``make(request: DriveRequest) -> Drive``, one required argument), run on the real clock
    with the ``--drive-option`` settings.
    """
    import functools
    import inspect

    from hil.conformance import FactorySpec, request_factory
    from servo_loop.run_setup import resolve_factory
    from spm_model import OptionError

    if drive in CONFORMANCE:
        make = resolve_factory(CONFORMANCE[drive])
        if drive == "canopen":
            from servo_loop.fieldbus.canopen_drive import CanopenDriveConfig

            CanopenDriveConfig.from_options(options)  # the options and the bus load, checked before anything starts
            return FactorySpec(drive, functools.partial(make, dict(options)))
        if options:
            raise OptionError("--drive-option", next(iter(options)), f"is not a setting of drive-check's {drive} "
                                                                     "(it takes none)")
        return FactorySpec(drive, make)
    if drive in ("",) or ":" not in str(drive):
        raise OptionError("--drive", drive, f"must be one of {', '.join(CONFORMANCE)} or module:callable "
                                            "(a conformance factory, or a drive factory taking a DriveRequest)")
    make = resolve_factory(drive)
    try:
        params = [p for p in inspect.signature(make).parameters.values()
                  if p.default is p.empty and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    except (TypeError, ValueError):
        params = []
    if params:  # a servo drive factory: make(request)
        return FactorySpec(drive, request_factory(make, options, int(max_sample_age_us * 1000)))
    if options:
        raise OptionError("--drive-option", next(iter(options)), f"{drive} is a conformance factory: it takes no "
                                                                 "--drive-option (a drive factory make(request) does)")
    return FactorySpec(getattr(make, "conformance_name", drive), make,
                       dict(getattr(make, "known_deviations", {}) or {}))


def bus_load_line(drive: str, options: dict, period_ns: int = 1_000_000) -> str | None:
    """``CAN bus: 6 frames and 703 bits per 1000 us cycle ... bus load 70.3%`` for ``--drive canopen``; else None."""
    if drive not in ("canopen", "canopen-sim"):
        return None
    if drive == "canopen":
        from hil.canopen_factory import BUS_OPTIONS
        from servo_loop.fieldbus.canopen_drive import CanopenDriveConfig

        cfg = CanopenDriveConfig.from_options(options, period_ns=period_ns)
        where = cfg.transport.describe() if any(k in options for k in BUS_OPTIONS) else \
            f"the rig's own: udp_multicast in a namespace of its own at {cfg.transport.bitrate_bps} bit/s"
        return f"CAN bus ({where}): {cfg.budget().describe()}"
    from hil.canopen_sim import TwinTiming

    return f"CAN bus (the canopen-sim twin): {TwinTiming(options, period_ns).budget.describe()}"


def run_conformance(spec, collector: _Collect | None = None) -> tuple[int, _Collect]:
    """Run the suite of ``hil.conformance`` for ``spec`` (a ``FactorySpec``) only; returns (pytest exit code, results)."""
    import tempfile
    from pathlib import Path

    import pytest

    if "hil.conformance" not in sys.modules:  # rewritten asserts: the failures show their values
        pytest.register_assert_rewrite("hil.conformance")
    import hil.conformance as conf

    col = collector or _Collect()
    with tempfile.TemporaryDirectory(prefix="spm-drive-check-") as tmp:
        mod = Path(tmp) / "test_drive_check.py"
        mod.write_text(SUITE_MODULE)
        ini = Path(tmp) / "pytest.ini"
        ini.write_text("[pytest]\n")
        conf.DRIVE_CHECK_SPECS = [spec]
        try:
            rc = pytest.main([str(mod), "-q", "-c", str(ini), "--rootdir", tmp, "-p", "no:cacheprovider",
                              "--no-header", "-rN"], plugins=[col])
        finally:
            conf.DRIVE_CHECK_SPECS = []
    return int(rc), col


class DriveCheck:
    name = "drive-check"
    help = ("run the drive conformance suite against a drive (a built-in name, or module:callable: a conformance "
            "factory or a drive factory); one line per check; exit 0 only if all pass")

    def add_arguments(self, p):
        from ..run_args import add_drive_options

        add_drive_options(p)
        p.set_defaults(drive=None)
        for a in p._actions:
            if a.dest == "drive":
                a.help = (f"the drive: {', '.join(CONFORMANCE)} (each with its own rig: canopen starts a drive node "
                          "in a namespace of its own unless the options name a bus), or module:callable")
                a.required = True
        p.add_argument("--max-sample-age-us", type=_number("--max-sample-age-us", 0.0, 1e6, "us"), default=0.0,
                       help="a drive factory's sample may be this old when read (default 0: latched at the read)")
        add_json(p)

    def run(self, args):
        import contextlib
        import io

        from ..main import emit_json
        from ..run_args import drive_options

        opts = drive_options(args)
        spec = conformance_spec(str(args.drive), opts, float(args.max_sample_age_us))
        load = bus_load_line(str(args.drive), opts)
        if load:
            print(load, file=sys.stderr if args.json else sys.stdout)
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc, col = run_conformance(spec)
        passed = sum(c["ok"] for c in col.checks)
        failed = len(col.checks) - passed
        if args.json:
            emit_json({"passed": passed, "failed": failed, "checks": col.checks})
        else:
            for c in col.checks:
                print(f"{'PASS' if c['ok'] else 'FAIL'}  {c['name']}" + (f"  {c['detail']}" if c["detail"] else ""))
            print(f"{passed} passed, {failed} failed")
        if not col.checks:
            sys.stderr.write(f"spm drive-check: no conformance test ran for {args.drive} (pytest exit {rc}): "
                             f"{buf.getvalue().strip().splitlines()[-1] if buf.getvalue().strip() else ''}\n")
            return 1
        return 0 if failed == 0 and rc == 0 else 1


class DriveNodeCmd:
    name = "drive-node"
    help = "the six-axis plant behind a CANopen CiA 402 device, on a CAN bus (udp_multicast in the project's namespace)"

    def add_arguments(self, p):
        from hil.drive_node_cli import add_arguments

        add_arguments(p)

    def run(self, args):
        from hil.drive_node import config_from_args, serve

        return serve(config_from_args(args))


COMMANDS = [DriveCheck(), DriveNodeCmd()]
