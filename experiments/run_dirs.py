"""Where ``spm launch`` puts its run directories, and what one says about its run.

Standard library only, so that ``spm monitor`` can tell a finished run at once, without the
seconds of imports the launch itself needs.

A launch's default run directory is ``runs/launch-YYYYmmdd-HHMMSS-PID`` under the working
directory (``PID``: the launcher's process id); ``--out DIR`` names another. In the order of a
run's life it holds ``launch.json`` (written when both processes are ready: endpoints,
namespace, run id, credentials, process ids), then ``servo.json`` (the servo's summary,
written as the servo ends) and ``summary.json`` (the launcher's, after both have ended).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

RUNS_ROOT = Path("runs")  # relative: under the working directory of spm launch
LAUNCH_PREFIX = "launch-"
CREDENTIALS_DIR = "credentials"  # RUN_DIR/credentials/: the run's credentials.json and users.txt, owner only
_NAME_RE = re.compile(r"launch-(\d{8}-\d{6})-(\d+)")


def default_run_dir(stamp: str, pid: int, root: Path = RUNS_ROOT) -> Path:
    """``root/launch-STAMP-PID``: the run directory of a launch without ``--out``.

    Parameters
    ----------
    stamp : str
        Local time as ``YYYYmmdd-HHMMSS``.
    pid : int
        The launcher's process id.
    root : Path
        The runs directory (default ``runs``).
    """
    return Path(root) / f"{LAUNCH_PREFIX}{stamp}-{pid}"


def launcher_pid(run_dir: Path) -> int | None:
    """The launcher's process id from a default run directory's name, or None for another name."""
    m = _NAME_RE.fullmatch(Path(run_dir).name)
    return int(m.group(2)) if m else None


def launch_run_dirs(root: Path = RUNS_ROOT) -> list[Path]:
    """The launch run directories under ``root`` (``launch-*``), oldest first (time in the name, then mtime)."""
    try:
        entries = [p for p in Path(root).iterdir() if p.name.startswith(LAUNCH_PREFIX) and p.is_dir()]
    except OSError:  # no runs directory yet
        return []

    def key(p: Path):
        m = _NAME_RE.fullmatch(p.name)
        try:
            mtime = p.stat().st_mtime
        except OSError:
            mtime = 0.0
        return (m.group(1) if m else "", mtime, p.name)

    return sorted(entries, key=key)


def newest_run_dir(root: Path = RUNS_ROOT, exclude=()) -> Path | None:
    """The newest launch run directory under ``root`` not in ``exclude``, or None."""
    skip = {Path(p).name for p in exclude}
    dirs = [p for p in launch_run_dirs(root) if p.name not in skip]
    return dirs[-1] if dirs else None


def pid_alive(pid: int, cmdline_has: bytes | None = None) -> bool:
    """Whether process ``pid`` exists (and, with ``cmdline_has``, its command line contains it: not a reused id)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    if cmdline_has is None:
        return True
    try:
        return cmdline_has in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:  # no /proc, or not ours to read: it exists
        return True


def read_json(path: Path):
    """The JSON in ``path``, or None when it is absent, unreadable or not JSON (yet: being written)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def run_status(run_dir: Path) -> tuple[str, str]:
    """What ``run_dir`` says about its run: ``(state, why)``.

    Returns
    -------
    tuple of str
        ``state`` is one of ``"absent"`` (no directory yet), ``"starting"`` (no ``launch.json``
        yet, its launcher alive or unknown), ``"ready"`` (``launch.json`` written, its servo
        alive) or ``"finished"`` (``summary.json`` or ``servo.json`` written, or its launcher
        or servo gone without them); ``why`` says how that was told, in words.
    """
    d = Path(run_dir)
    if not d.is_dir():
        return "absent", f"{d} does not exist yet"
    if (d / "summary.json").is_file():
        return "finished", "its summary.json is written"
    if (d / "servo.json").is_file():
        return "finished", "its servo has ended (servo.json is written)"
    info = read_json(d / "launch.json")
    if (d / "launch.json").is_file():
        pid = ((info or {}).get("pids") or {}).get("servo") if isinstance(info, dict) else None
        if isinstance(pid, int) and not pid_alive(pid, b"servo_loop"):
            return "finished", f"its servo (pid {pid}) is gone and left no servo.json"
        return "ready", "launch.json is written"
    pid = launcher_pid(d)
    if pid is not None and not pid_alive(pid):
        return "finished", f"its launcher (pid {pid}) is gone and the run never got ready (no launch.json)"
    return "starting", "no launch.json yet"
