"""``spm drive-check`` (the drive conformance suite against any factory) and ``spm drive-node`` (the CANopen node)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from spm_model import ParameterError

from ..args import add_json

REPO_TESTS = Path(__file__).resolve().parents[2] / "tests"
SUITE = REPO_TESTS / "test_drive_conformance.py"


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


def run_conformance(spec: str, collector: _Collect | None = None) -> tuple[int, _Collect]:
    """Run the suite for the factory ``spec`` (``module:callable``) only; returns (pytest exit code, results)."""
    import pytest

    if ":" not in spec:
        raise ParameterError("--drive", spec, "must be module:callable (a conformance factory)")
    if not SUITE.exists():
        raise ParameterError("--drive", spec, f"the conformance suite is not installed here ({SUITE})")
    from drive_conformance import factories_from_env  # noqa: F401 -- validates below

    col = collector or _Collect()
    env_before = os.environ.get("SPM_DRIVE_FACTORY")
    os.environ["SPM_DRIVE_FACTORY"] = spec
    try:
        from drive_conformance import ConformanceConfigError, factories_from_env as f_env

        try:
            (fac,) = f_env()
        except ConformanceConfigError as e:
            raise ParameterError("--drive", spec, str(e)) from None
        rc = pytest.main([str(SUITE), "-q", "-p", "no:cacheprovider", "-k", f"TestDriveConformance and {fac.name}",
                          "--no-header", "-rN"], plugins=[col])
    finally:
        if env_before is None:
            os.environ.pop("SPM_DRIVE_FACTORY", None)
        else:
            os.environ["SPM_DRIVE_FACTORY"] = env_before
    return rc, col


class DriveCheck:
    name = "drive-check"
    help = "run the drive conformance suite against a drive factory (module:callable); exit 0 only if all pass"

    def add_arguments(self, p):
        p.add_argument("--drive", required=True, metavar="MODULE:CALLABLE",
                       help="the factory (e.g. hil.canopen_factory:conformance_node)")
        add_json(p)

    def run(self, args):
        from ..main import emit_json

        spec = str(args.drive)
        if ":" not in spec or spec.startswith(":") or spec.endswith(":"):
            raise ParameterError("--drive", spec, "must be module:callable (a conformance factory)")
        if str(REPO_TESTS) not in sys.path:
            sys.path.insert(0, str(REPO_TESTS))
        import contextlib
        import io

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
            sys.stderr.write(f"spm drive-check: no conformance test ran for {spec} (pytest exit {rc})\n")
            return 1
        return 0 if failed == 0 and rc == 0 else 1


class DriveNodeCmd:
    name = "drive-node"
    help = "the six-axis plant behind a CANopen CiA 402 device, on a CAN bus (udp_multicast in the project's namespace)"

    def add_arguments(self, p):
        from hil.drive_node import add_arguments

        add_arguments(p)

    def run(self, args):
        from hil.drive_node import config_from_args, serve
        from servo_loop.fieldbus.transport import TransportSetupError

        cfg = config_from_args(args)
        try:
            prio = int(str(args.rt_priority), 0)
        except ValueError:
            raise ParameterError("--rt-priority", args.rt_priority, "must be a SCHED_FIFO priority in [0, 99]") from None
        if not 0 <= prio <= 99:
            raise ParameterError("--rt-priority", args.rt_priority, "must be a SCHED_FIFO priority in [0, 99]")
        try:
            return serve(cfg, prio)
        except TransportSetupError as e:
            sys.stderr.write(f"spm drive-node: error: {e}\n")
            return 3


COMMANDS = [DriveCheck(), DriveNodeCmd()]
