"""Every option of every ``spm`` subcommand, walked with bad values ("Bad configuration and commands").

The contract: an invalid option or configuration value fails before anything starts (no
process spawned, no run directory or file written, no simulation run), with exactly one line
on stderr naming the parameter, the value and what is allowed, nothing on stdout, and exit
code 2.

The options are found by introspecting ``spm_cli.main.build_parser()``, so an option added
later is walked automatically: numeric options (the ``spm_cli.run_args._number`` parsers,
which carry their range, and plain ``int``/``float``) and choice options get derived bad
values; every other option needs bad values in ``BAD_VALUES`` (and plain numeric ones a range
in ``RANGES``), and ``test_every_option_is_walked`` fails for one that has none. Boolean flags
(``store_true``) and ``--help`` have no bad value and are skipped explicitly.

Each case runs the CLI (``spm CMD OPT=VALUE ...``) in its own process, in its own session, in a
fresh empty working directory (plus the files the case itself needs), with a marker in its
environment. The processes are forked from one warm forkserver (``tests.support.cli_cases``)
that imported the command line once, instead of starting an interpreter per case; a background thread watches ``/proc`` for any other process carrying the
marker (a child started: the dynamics server, the servo, sweep workers). The cases run in a
small thread pool; each one's result is asserted by its own parametrized test.
``spm launch``, ``spm soak`` and ``spm demo`` start real processes for valid input: they are
only ever run here with a bad value (and a case that is not refused is killed at the timeout).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from spm_cli.main import build_parser
from tests.support.cli_cases import CaseRunner

REPO = Path(__file__).resolve().parents[2]
MARK = "SPM_BAD_OPTION_CASE"
CASE_TIMEOUT_S = 30.0
WORKERS = 4
CSV_HEAD = "t,x,y,z,alpha,beta,gamma\n"
DIST_HEAD = "t,fx,fy,fz,mx,my,mz,abx,aby,abz\n"

# ---------------------------------------------------------------------------------------------
# Fixture files the bad values point to ({FIX}/name); "missing*" names are never created.

FIXTURE_FILES = {
    "a_file.txt": "a regular file, not a directory\n",
    "bad_header.csv": "time,x,y\n0,0,0\n",
    "bad_row.csv": CSV_HEAD + "0,0,0,0,0,0,0\n1,0,abc,0,0,0,0\n",
    "stroke.csv": CSV_HEAD + "0,0,0,0,0,0,0\n1,0.5,0,0,0,0,0\n",  # 0.5 m off home: far outside the stroke
    "short.csv": CSV_HEAD + "0,0,0,0,0,0,0\n1,0,0,0.001,0,0,0\n",  # a valid command of 1 s: shorter than the run
    "binary.csv": b"\xff\xfe\x00\x81 not text\n",
    "dist_nan.csv": DIST_HEAD + "0,0,0,0,0,0,0,0,0,0\n1,nan,0,0,0,0,0,0,0,0\n",
    "not_json.json": "{not json",
    "list.json": "[1, 2]",
    "auth_unknown.json": json.dumps({"usrpwd": {"bogus": 1}}),
    "auth_nodict.json": json.dumps({"usrpwd": {"user": "u", "password": "p"}}),  # the old format: refused
    # well-formed credentials, but readable by others (mode 0644 as written here): refused for the mode
    "creds_open.json": json.dumps({"kind": "spm-credentials", "version": 1, "dictionary_file": "creds_users.txt",
                                   "users": {r: f"pw-{r}" for r in ("servo", "dynamics", "launcher", "monitor")}}),
    "creds_users.txt": "".join(f"{r}:pw-{r}\n" for r in ("servo", "dynamics", "launcher", "monitor")),
    "a_dir_with_creds/credentials.json": "{}",
    "empty_dir/": None,
    "dir.html/": None,
    "trace_bad/record.json": "{oops",
    "not_toml.toml": "draws = = 1\n",
    "study_unknown.toml": "bogus = 1\n",
    "study_draws.toml": "draws = 0\n",
    "study_payload.toml": "payload_errors = [{uniform = [0.3, 0.1]}]\n",
    "study_bad.yaml": "draws: [1\n",
    "study_list.yaml": "- 1\n- 2\n",
}


def make_fixtures(root: Path) -> None:
    for name, content in FIXTURE_FILES.items():
        p = root / name
        if content is None:
            p.mkdir(parents=True, exist_ok=True)
            continue
        p.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)


# ---------------------------------------------------------------------------------------------
# Valid companion arguments (and files in the case's working directory) per command. They must
# not start anything by themselves once the bad value is refused; where a bad value slips
# through they keep the damage small (a fresh --out in the working directory, a quick sweep,
# a 1 s monitor, a servo configuration with a short start timeout).


def valid_servo_config() -> dict:
    from servo_loop.process import ServoProcessConfig

    return json.loads(ServoProcessConfig(run={"duration_s": 1.0}, start_timeout_s=3.0, no_auth=True).to_json())


BASE = {
    "simulate": ["--out", "out"],
    "launch": ["--out", "out"],
    "soak": ["--out", "out"],
    "sweep": ["--out", "out", "--quick", "--no-progress"],
    "study": ["--out", "out", "--quick", "--no-progress"],
    "servo": ["--run-dir", "run"],
    "monitor": ["--duration", "1"],  # the newest run directory under runs/: none in a case's directory
    "dynamics-server": ["--run-dir", "dyn", "--no-auth"],
    "drive-check": ["--drive", "simulated"],
}
POSITIONALS = {"report": ["rep"], "credentials": ["cr"]}  # valid positional arguments, replaced by a positional's bad value


def base_files() -> dict:
    return {
        "servo": {"run/servo_config.json": json.dumps(valid_servo_config(), indent=1)},
        "report": {"rep/summary.json": "{}", "rep/options.json": "{}"},  # detect_kind: a simulate run dir
    }


# ---------------------------------------------------------------------------------------------
# Bad values of the options whose bad values cannot be derived from their type.


@dataclass(frozen=True)
class V:
    """One bad value; ``expect``: a substring the error must contain instead of the value itself
    (comma lists that name the bad item); ``names``: further accepted names of the parameter;
    ``extra``: more valid arguments; ``files``: files to create in the working directory."""

    value: str
    expect: str | None = None
    names: tuple = ()
    extra: tuple = ()
    files: tuple = ()  # ((relpath, text), ...)


TRAJ = ["{FIX}/missing.csv", "{FIX}/bad_header.csv", "{FIX}/stroke.csv", "{FIX}/binary.csv", "{FIX}/empty_dir",
        "aggressive:0", "aggressive:abc", "aggressive:2",
        "{FIX}/short.csv"]  # 1 s of command for the default 10 s run: refused, not cut
TRAJ_SHORT = ["{FIX}/missing.csv", "{FIX}/stroke.csv", "{FIX}/short.csv"]
DIST = ["bogus", "{FIX}/dist_nan.csv", "{FIX}/binary.csv"]
DIST_SHORT = ["bogus", "{FIX}/dist_nan.csv"]
OUT_DIR = ["{FIX}/a_file.txt", "{FIX}/a_file.txt/sub"]  # an existing file; a path under a file
# directories nothing can be created in, even by root: /sys refuses mkdir (EPERM), /proc has no such entry
UNWRITABLE = ["/sys/spm-unwritable", "/proc/spm-unwritable/sub"]
NAMESPACE = ["a/*", "a/**/b", "x$y", "a//b", ""]
NAMESPACE_SHORT = ["a/**/b", ""]
ENDPOINT = ["garbage", "tcp/10.1.2.3:7447", "tcp/127.0.0.1:99999"]  # malformed; not loopback; bad port
TIMING = ["bogus", "pc:3:2", "period:0", "fast:1", "pc:nan:3"]
DELAY = ["bogus", "const:-1", "uniform:5:1", "normal:x:1"]
AUTH = ["{FIX}/missing.json", "{FIX}/not_json.json", "{FIX}/list.json", "{FIX}/auth_unknown.json",
        "{FIX}/creds_open.json"]
AUTH_SHORT = ["{FIX}/missing.json", "{FIX}/auth_nodict.json", "{FIX}/creds_open.json"]
TLS_REST = ("--tls-cert", "{FIX}/a_file.txt", "--tls-key", "{FIX}/a_file.txt")  # the other two TLS files
STALENESS = ["bogus", "uniform:5:1", "trace:{FIX}/empty_dir", "trace:{FIX}/trace_bad", "pc:2:3:11", "pc:2:3:1:2:3",
             "pc:2:3:-0.1", "pc0:2:3:0.1", "pc0:3:2", "pc:2:3:nan"]
# not tcp://HOST:PORT (no port, no host, port out of range, another protocol) nor local:N with 1 <= N <= 256
SCHEDULER = ["bogus", "tcp://127.0.0.1", "tcp://:8786", "tcp://127.0.0.1:99999", "tls://127.0.0.1:8786", "local:0",
             "local:abc", "local:1.5", "local:257", ""]
BAD_LAUNCH_JSON = json.dumps({"endpoints": {"servo": ["tcp/127.0.0.1:9"]}})  # no namespace, no options
# a name that is no drive, a module or a callable that cannot be imported, something not callable, a
# callable that fails when called with a DriveRequest
DRIVE = ["bogus", "no_such_module_xyz:make", "hil.factory:no_such", "servo_loop.drive:N_AXES", "json:dumps"]
DRIVE_SHORT = ["bogus", "hil.factory:no_such"]
DRIVE_OPTION = ["novalue", "=x"]

BAD_VALUES: dict[tuple[str, str], list] = {
    ("model", "--pose"): ["abc", "1,2,3", "nan,0,0,0,0,0", ""],
    ("model", "--twist"): ["0,0,0,0,0,inf", "a,b,c,d,e,f"],
    ("simulate", "--trajectory"): TRAJ,
    ("simulate", "--disturbance"): DIST,
    ("simulate", "--plot"): OUT_DIR + UNWRITABLE,
    ("simulate", "--out"): OUT_DIR + UNWRITABLE,
    ("simulate", "--staleness"): STALENESS,
    ("simulate", "--drive"): DRIVE + ["canopen"],  # the real CANopen master: refused in virtual time
    ("simulate", "--drive-option"): DRIVE_OPTION + [V("bitrate=500000", extra=("--drive", "canopen-sim")),
                                                    V("tpdo_back_us=2000", expect="2000", extra=("--drive", "canopen-sim")),
                                                    V("bogus=1", expect="bogus", extra=("--drive", "canopen-sim"))],
    ("launch", "--drive"): DRIVE_SHORT,
    ("launch", "--drive-option"): DRIVE_OPTION[:1] + [V("bitrate=500000", extra=("--drive", "canopen")),
                                                      V("node_id=0", expect="0", extra=("--drive", "canopen")),
                                                      V("interface=vcan", expect="vcan", extra=("--drive", "canopen")),
                                                      V("heartbeat_ms=x", expect="x", extra=("--drive", "canopen")),
                                                      V("node_cpu=4096", expect="4096", extra=("--drive", "canopen")),
                                                      V("servo_cpu=x", expect="x", extra=("--drive", "canopen"))],
    ("demo", "--drive"): DRIVE_SHORT,
    ("demo", "--drive-option"): DRIVE_OPTION[1:],
    ("servo", "--drive"): DRIVE_SHORT,
    ("dynamics-server", "--config"): ["{FIX}/missing.json", "{FIX}/not_json.json", "{FIX}/list.json",
                                      "{FIX}/auth_unknown.json"],
    ("launch", "--trajectory"): TRAJ_SHORT,
    ("launch", "--disturbance"): DIST_SHORT,
    ("launch", "--plot"): OUT_DIR[:1],
    ("launch", "--out"): OUT_DIR[1:],
    ("launch", "--dynamics-timing"): TIMING[1:3],
    ("launch", "--publish-delay"): DELAY[:2],
    ("launch", "--extra-compute"): DELAY[2:3],
    ("launch", "--rt-cpus"): ["a,b", "-1", "0,4096"],
    ("launch", "--spin-us"): ["-1", "nan", "abc"],
    ("launch", "--namespace"): NAMESPACE_SHORT,
    ("launch", "--auth-file"): AUTH_SHORT,
    ("servo", "--run-dir"): ["{FIX}/missing_dir", "{FIX}/a_file.txt", "{FIX}/empty_dir"],
    ("servo", "--config"): ["{FIX}/missing.json", "{FIX}/not_json.json", "{FIX}/empty_dir"],
    ("servo", "--connect"): ENDPOINT[:2],
    ("servo", "--namespace"): NAMESPACE_SHORT,
    ("dynamics-server", "--namespace"): NAMESPACE[:1] + NAMESPACE[2:4],
    ("dynamics-server", "--listen"): ENDPOINT[:2] + [V("tcp/127.0.0.1", extra=("--allow-remote",))],
    ("dynamics-server", "--connect"): ENDPOINT[1:],
    ("dynamics-server", "--timing"): TIMING[:1] + TIMING[3:],
    ("dynamics-server", "--publish-delay"): DELAY[:1] + DELAY[3:],
    ("dynamics-server", "--extra-compute"): DELAY[1:3],
    ("dynamics-server", "--server-id"): ["", "x" * 65],
    ("dynamics-server", "--run-dir"): OUT_DIR + UNWRITABLE[:1],
    ("dynamics-server", "--auth-file"): AUTH[:1] + AUTH[3:] + AUTH_SHORT[1:2],
    ("servo", "--auth-file"): AUTH_SHORT,
    ("credentials", "directory"): ["{FIX}/a_file.txt", "{FIX}/a_dir_with_creds"],
    ("credentials", "--tls-ca"): [V("{FIX}/missing.pem", extra=TLS_REST), V("{FIX}/a_file.txt", expect="--tls-cert")],
    ("credentials", "--tls-cert"): [V("{FIX}/missing.pem", extra=("--tls-ca", "{FIX}/a_file.txt", "--tls-key",
                                                                  "{FIX}/a_file.txt"))],
    ("credentials", "--tls-key"): [V("{FIX}/empty_dir", extra=TLS_REST[:2] + ("--tls-ca", "{FIX}/a_file.txt"))],
    # a directory that does not exist yet, or has no launch.json yet, is waited for: not bad
    ("monitor", "--run-dir"): OUT_DIR + [
        V("rd", files=(("rd/launch.json", "{oops"),)),
        V("rd", files=(("rd/launch.json", BAD_LAUNCH_JSON),)),
        V("rd", files=(("rd/launch.json", json.dumps(
            {"endpoints": {"servo": ["tcp/127.0.0.1:9"]}, "namespace": "a/*", "options": {}})),)),
        V("rd", files=(("rd/launch-20261216-120000-1/launch.json", "{}"),)),  # the runs directory itself
        V("rd", extra=("--next",)),
        V("rd", expect="tcp/127.0.0.1:9", extra=("--connect", "tcp/127.0.0.1:9", "--namespace", "spm"))],
    ("monitor", "--connect"): [V(e, extra=("--namespace", "spm")) for e in ENDPOINT[:2]] + ["tcp/127.0.0.1:9"],
    ("monitor", "--namespace"): [V(n, extra=("--connect", "tcp/127.0.0.1:9")) for n in NAMESPACE[2:3] + [""]]
    + ["spm"],  # without --connect
    ("monitor", "--auth-file"): AUTH[:2] + AUTH[4:] + [V(AUTH[2], extra=("--connect", "tcp/127.0.0.1:9",
                                                                          "--namespace", "spm"))],
    # paper: defined for 10 s, not for --minutes 10
    ("soak", "--trajectory"): ["{FIX}/bad_row.csv", "{FIX}/binary.csv", "paper", "aggressive:nan"],
    ("soak", "--out"): OUT_DIR + UNWRITABLE[:1],
    ("soak", "--disturbance"): DIST_SHORT,
    ("sweep", "--out"): OUT_DIR + UNWRITABLE[1:],
    ("sweep", "--controllers"): [V("enhanced,lqr", expect="lqr"), ""],
    ("sweep", "--trajectories"): [V("paper,{FIX}/missing.csv", expect="{FIX}/missing.csv"), "{FIX}/stroke.csv",
                                  "{FIX}/short.csv"],  # 1 s against --quick's 2 s runs
    ("sweep", "--ages"): ["0,abc", V("0,-1", expect="-1"), V("5,10", expect="(5.0, 10.0)"), ""],
    ("sweep", "--disturbances"): [V("forces,bogus", expect="bogus"), ""],
    ("sweep", "--payload-errors"): [V("0,2", expect="2"), "0,nan"],
    ("sweep", "--compensation"): [V("none,bogus", expect="bogus")],
    ("sweep", "--trace"): ["{FIX}/empty_dir", ""],
    ("sweep", "--delays"): ["abc", "0,nan", V("0,-5", expect="-5", extra=("--real",))],
    ("sweep", "--scheduler"): SCHEDULER,
    ("study", "FILE"): ["{FIX}/missing.toml", "{FIX}/not_toml.toml", "{FIX}/study_unknown.toml",
                        V("{FIX}/study_draws.toml", names=("--draws",)),
                        V("{FIX}/study_payload.toml", names=("--payload-errors",)),
                        "{FIX}/study_bad.yaml", "{FIX}/study_list.yaml", "{FIX}/a_file.txt", "{FIX}/binary.csv"],
    ("study", "--out"): OUT_DIR + UNWRITABLE[:1],
    ("study", "--controllers"): [V("enhanced,lqr", expect="lqr"), "enhanced,enhanced", ""],
    ("study", "--trajectories"): [V("paper,{FIX}/missing.csv", expect="{FIX}/missing.csv"), "{FIX}/stroke.csv",
                                  "aggressive:2", "{FIX}/short.csv"],
    ("study", "--payload-errors"): [V("0,2", expect="2"), "abc", "uniform:0.2:0.1", "uniform:0:x", ""],
    ("study", "--disturbance-scales"): ["-1", "uniform:0:11", "nan"],
    ("study", "--timing"): ["bogus", "uniform:5:1"],
    ("study", "--disturbance"): DIST_SHORT,
    ("study", "--tolerance-ages"): ["5,10", V("0,-1", expect="-1"), "abc"],
    ("study", "--scheduler"): SCHEDULER[:3] + SCHEDULER[5:7],
    ("report", "DIR"): ["{FIX}/missing_dir", "{FIX}/empty_dir", "{FIX}/a_file.txt"],
    ("drive-check", "--drive"): ["nonsense", "no_such_module_xyz:make", "hil.conformance:no_such_factory",
                                 "servo_loop.drive:N_AXES"],
    ("drive-check", "--drive-option"): ["novalue", V("bitrate=500000", extra=("--drive", "canopen")),
                                        V("node_id=0", expect="0", extra=("--drive", "canopen")),
                                        V("x=1", expect="x", extra=("--drive", "simulated"))],
    ("drive-node", "--channel"): ["10.0.0.1", "ff15::1", V("ws://10.1.2.3:5000/", extra=("--interface", "remote"))],
    ("drive-node", "--bitrate"): ["999", "fast"],
    ("drive-node", "--netns"): ["a/b", "none"],
    ("drive-node", "--port"): ["80", "x"],
    ("drive-node", "--node-id"): ["0", "128", "x"],
    ("drive-node", "--run-dir"): OUT_DIR,
    ("drive-node", "--disturbance"): DIST_SHORT,
    ("drive-node", "--payload-error"): ["abc", "5"],
    ("drive-node", "--inject-at"): ["-1", "x"],
    ("drive-node", "--inject-code"): ["0x10", "x"],
    ("drive-node", "--duration"): ["0", "x"],
    ("drive-node", "--rt-priority"): ["100", "x"],
    ("drive-node", "--cpu"): ["x", "4096"],
    ("report", "--out"): ["x.txt", "{FIX}/dir.html", "{FIX}/a_file.txt/r.html"],
}

# plain int/float options: the values outside their range (the non-numbers are derived)
RANGES: dict[tuple[str, str], list] = {
    ("dynamics-server", "--seed"): ["-1", str(2 ** 32)],
    ("dynamics-server", "--drop-probability"): ["-0.1", "1.5"],
    ("dynamics-server", "--run-id"): ["-1", str(2 ** 64)],
}

# more bad values, for combinations with other options (which a type cannot know about)
EXTRA: dict[tuple[str, str], list] = {
    ("simulate", "--duration"): ["20",  # the paper's trajectory is defined for 10 s
                                 V("5", extra=("--trajectory", "{FIX}/short.csv"))],  # a CSV of 1 s: not cut
    ("launch", "--duration"): ["20", V("3", extra=("--trajectory", "{FIX}/short.csv"))],
    ("launch", "--out"): UNWRITABLE[:1],  # unwritable: refused before either process starts
    ("launch", "--plot"): UNWRITABLE[1:],
    ("demo", "--duration"): ["20"],
    ("sweep", "--duration"): ["20", V("20", extra=("--real",))],
    ("sweep", "--controllers"): [V("frozen", extra=("--real",))],  # the real system has no frozen controller
    ("sweep", "--trajectories"): [V("{FIX}/missing.csv", extra=("--real",))],
    ("sweep", "--scheduler"): [V("local:1", extra=("--real",))],  # --real runs on this machine, one run at a time
    ("sweep", "--workers"): [V("2", extra=("--scheduler", "local:1"))],  # the pool's size; Dask has its workers
    ("study", "--duration"): ["20"],  # the paper's trajectory is defined for 10 s
    ("study", "--workers"): [V("2", extra=("--scheduler", "local:1"))],
}

# servo_config.json files: (label, content (dict or text), substrings the error line must contain)
_SC = valid_servo_config()
CONFIG_CASES = [
    ("unknown-key", {**_SC, "bogus_key": 1}, ["bogus_key"]),
    ("start-timeout-negative", {**_SC, "start_timeout_s": -1}, ["start_timeout_s", "-1"]),
    ("start-timeout-string", {**_SC, "start_timeout_s": "x"}, ["start_timeout_s", "'x'"]),
    ("run-duration-string", {**_SC, "run": {"duration_s": "x"}}, ["duration", "'x'"]),
    ("run-controller", {**_SC, "run": {"controller": "lqr"}}, ["controller", "lqr"]),
    ("run-unknown-key", {**_SC, "run": {"bogus": 1}}, ["bogus"]),
    ("run-not-object", {**_SC, "run": "x"}, ["run", "'x'"]),
    ("namespace-wildcard", {**_SC, "namespace": "a/*"}, ["namespace", "a/*"]),
    ("listen-remote", {**_SC, "listen": ["tcp/10.1.2.3:7447"]}, ["listen", "tcp/10.1.2.3:7447"]),
    ("connect-string", {**_SC, "connect": "tcp/127.0.0.1:7447"}, ["connect", "tcp/127.0.0.1:7447"]),
    ("rt-string", {**_SC, "rt": "x"}, ["rt", "'x'"]),
    ("rt-unknown-key", {**_SC, "rt": {"bogus": 1}}, ["rt", "bogus"]),
    ("rt-priority", {**_SC, "rt": {"priority": 500}}, ["priority", "500"]),
    ("rt-spin-negative", {**_SC, "rt": {"spin_us": -1}}, ["spin", "-1"]),
    ("rearm-unknown-key", {**_SC, "rearm": {"bogus": 1}}, ["rearm", "bogus"]),
    ("rearm-hold-negative", {**_SC, "rearm": {"hold_s": -1}}, ["hold_s", "-1"]),
    ("stale-after-negative", {**_SC, "stale_after_ms": -1}, ["stale_after_ms", "-1"]),
    ("record-every-zero", {**_SC, "record_every": 0}, ["record_every", "0"]),
    ("autostart-string", {**_SC, "autostart": "yes"}, ["autostart", "yes"]),
    ("run-id-string", {**_SC, "run_id": "x"}, ["run_id", "'x'"]),
    ("auth-file-missing", {**_SC, "auth_file": "/nonexistent/auth.json", "no_auth": False},
     ["auth", "/nonexistent/auth.json"]),
    ("no-credentials", {**_SC, "no_auth": False}, ["auth_file", "None", "credentials"]),
    ("no-auth-string", {**_SC, "no_auth": "yes"}, ["no_auth", "yes"]),
    ("invalid-json", "{\"namespace\": ", ["servo_config.json", "JSON"]),
    ("json-array", "[1, 2]", ["servo_config.json", "[1, 2]"]),
]

# ---------------------------------------------------------------------------------------------
# Walking the parser


def subcommands() -> dict[str, argparse.ArgumentParser]:
    p = build_parser()
    return dict(p._subparsers._group_actions[0].choices)


def option_name(a: argparse.Action) -> str:
    longs = [o for o in a.option_strings if o.startswith("--")]
    return longs[0] if longs else (a.option_strings[0] if a.option_strings else (a.metavar or a.dest))


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(float(x))


def derived_values(cmd: str, a: argparse.Action) -> list | None:
    """Bad values from the option's kind, or None when its kind does not say what is bad."""
    if a.choices is not None:
        return ["bogus-choice"]
    b = getattr(a.type, "bounds", None)
    if b is not None:  # spm_cli.run_args._number: a number in a range
        vals = ["abc", "nan", "inf", _num(b["lo"] if b["lo_open"] else b["lo"] - 1), _num(b["hi"] + 1)]
        if b["integer"]:
            vals.append("1.5")
        return vals
    if a.type in (int, float):
        rng = RANGES.get((cmd, option_name(a)))
        if rng is None:
            return None  # a range is needed: a plain number type does not carry one
        return (["abc", "1.5", "nan"] if a.type is int else ["abc", "nan", "inf"]) + list(rng)
    return None


def walk():
    """``(cmd, action, kind)`` for every action of every subcommand; kind: skip, derived, table, uncovered."""
    out = []
    for cmd, sp in subcommands().items():
        for a in sp._actions:
            if isinstance(a, (argparse._HelpAction, argparse._StoreTrueAction)):
                out.append((cmd, a, "skip"))  # flags: no bad value exists
                continue
            if a.nargs == 0:
                out.append((cmd, a, "uncovered"))  # another zero-argument action: decide what is bad
                continue
            key = (cmd, option_name(a))
            if derived_values(cmd, a) is not None:
                out.append((cmd, a, "derived"))
            elif key in BAD_VALUES:
                out.append((cmd, a, "table"))
            else:
                out.append((cmd, a, "uncovered"))
    return out


@dataclass
class Case:
    cmd: str
    option: str  # "--opt", a positional's metavar, or "servo_config.json"
    value: str
    positional: bool = False
    expect: str | None = None
    names: tuple = ()
    extra: tuple = ()
    files: tuple = ()
    json_flag: bool = False
    config: str | None = None  # the servo_config.json text of a configuration case
    config_expect: tuple = ()
    id: str = ""
    n: int = 0


def build_cases() -> list[Case]:
    cases = []
    subs = subcommands()
    for cmd, a, kind in walk():
        if kind not in ("derived", "table"):
            continue
        opt = option_name(a)
        key = (cmd, opt)
        vals = list(derived_values(cmd, a) or []) + list(BAD_VALUES.get(key, [])) + list(EXTRA.get(key, []))
        has_json = any("--json" in x.option_strings for x in subs[cmd]._actions)
        for i, v in enumerate(vals):
            v = v if isinstance(v, V) else V(v)
            cases.append(Case(cmd, opt, v.value, positional=not a.option_strings, expect=v.expect, names=v.names,
                              extra=v.extra, files=v.files, json_flag=has_json and i % 2 == 1))
    for label, content, expect in CONFIG_CASES:
        text = content if isinstance(content, str) else json.dumps(content, indent=1)
        cases.append(Case("servo", "servo_config.json", label, config=text, config_expect=tuple(expect)))
    seen: dict[str, int] = {}
    for i, c in enumerate(cases):
        c.n = i
        base = f"{c.cmd} {c.option}={c.value}" if c.config is None else f"servo servo_config.json:{c.value}"
        if c.extra:
            base += " " + " ".join(c.extra)
        if c.json_flag:
            base += " --json"
        n = seen.get(base, 0)
        seen[base] = n + 1
        c.id = base if n == 0 else f"{base} #{n + 1}"
    return cases


CASES = build_cases()

# ---------------------------------------------------------------------------------------------
# Running the cases


class ProcWatch:
    """Every process whose environment carries ``MARK=<case marker>``, scanned from /proc every 100 ms."""

    def __init__(self):
        self.seen: dict[str, set] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def start(self):
        self._t.start()
        return self

    def stop(self):
        self._stop.set()
        self._t.join(2.0)

    def scan(self) -> None:
        key = MARK.encode() + b"="
        for d in os.listdir("/proc"):
            if not d.isdigit():
                continue
            try:
                env = Path(f"/proc/{d}/environ").read_bytes()
            except OSError:
                continue
            for item in env.split(b"\0"):
                if item.startswith(key):
                    with self._lock:
                        self.seen.setdefault(item[len(key):].decode(), set()).add(int(d))
                    break

    def pids(self, marker: str) -> set:
        with self._lock:
            return set(self.seen.get(marker, ()))

    def _run(self):
        while not self._stop.is_set():
            self.scan()
            self._stop.wait(0.1)


@dataclass
class Result:
    argv: list
    rc: int | None
    stdout: str
    stderr: str
    wall_s: float
    timed_out: bool
    children: list = field(default_factory=list)
    files_before: dict = field(default_factory=dict)
    files_after: dict = field(default_factory=dict)


def _tree(root: Path) -> dict:
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.stat()
        out[str(p.relative_to(root)) + ("/" if p.is_dir() else "")] = (st.st_size, st.st_mtime_ns) \
            if p.is_file() else None
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def run_case(case: Case, fix: Path, root: Path, watch: ProcWatch, files_of: dict, runner: CaseRunner) -> Result:
    cwd = root / f"case{case.n:04d}"
    cwd.mkdir()
    files = dict(files_of.get(case.cmd, {}))
    files.update(dict(case.files))
    if case.config is not None:
        files["run/servo_config.json"] = case.config
    for rel, text in files.items():
        p = cwd / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    value = case.value.replace("{FIX}", str(fix))
    base = list(BASE.get(case.cmd, []))
    if case.positional:
        args = [value]
    else:
        base += POSITIONALS.get(case.cmd, [])
        args = [] if case.config is not None else [f"{case.option}={value}"]
    extra = [e.replace("{FIX}", str(fix)) for e in case.extra]
    argv = [sys.executable, "-m", "spm_cli.main", case.cmd, *base, *args, *extra,
            *(["--json"] if case.json_flag else [])]
    marker = uuid.uuid4().hex
    env = {**os.environ, MARK: marker, "PYTHONPATH": os.pathsep.join(
        [str(REPO), *([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])])}
    before = _tree(cwd)
    io_dir = root / f"io{case.n:04d}"  # outside the case's directory, whose tree is checked
    io_dir.mkdir()
    t0 = time.monotonic()
    rc, timed_out, pid = runner.run(argv[3:], cwd, env, io_dir, CASE_TIMEOUT_S)
    wall = time.monotonic() - t0
    out, err = (io_dir / "stdout").read_text(errors="replace"), (io_dir / "stderr").read_text(errors="replace")
    watch.scan()
    children = sorted(watch.pids(marker) - {pid})
    for pid in children:  # started although the input was bad: do not leave it running
        if _alive(pid):
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
    return Result(argv[3:], rc, out, err, wall, timed_out, children, before, _tree(cwd))


def _selected(request) -> list[Case]:
    ids = set()
    for item in request.session.items:
        cs = getattr(item, "callspec", None)
        if cs is not None and "case" in cs.params and getattr(item, "module", None) is sys.modules[__name__]:
            ids.add(cs.params["case"].id)
    return [c for c in CASES if c.id in ids]


@pytest.fixture(scope="module")
def results(request, tmp_path_factory):
    fix = tmp_path_factory.mktemp("bad-option-fixtures")
    make_fixtures(fix)
    root = tmp_path_factory.mktemp("bad-option-cases")
    files_of = base_files()
    watch = ProcWatch().start()
    todo = _selected(request)
    runner = CaseRunner()
    t0 = time.monotonic()
    try:
        with ThreadPoolExecutor(WORKERS) as ex:
            res = dict(zip([c.id for c in todo],
                           ex.map(lambda c: run_case(c, fix, root, watch, files_of, runner), todo)))
    finally:
        watch.stop()
    walls = sorted(r.wall_s for r in res.values())
    if walls:
        sys.stderr.write(f"\n{len(walls)} bad-option cases in {time.monotonic() - t0:.1f} s, {WORKERS} workers; "
                         f"per case median {walls[len(walls) // 2]:.2f} s, max {walls[-1]:.2f} s\n")
    if os.environ.get("SPM_BAD_OPTIONS_TIMES"):
        by_cmd: dict = {}
        for c in todo:
            by_cmd.setdefault(c.cmd, []).append(res[c.id].wall_s)
        for k, v in sorted(by_cmd.items(), key=lambda kv: -sum(kv[1])):
            sys.stderr.write(f"  {k:16s} {len(v):4d} cases, mean {sum(v) / len(v):.2f} s, total {sum(v):.0f} s\n")
    res["_fix"] = fix
    return res


# ---------------------------------------------------------------------------------------------
# The contract


def _names(case: Case) -> list[str]:
    n = [case.option, case.option.lstrip("-"), case.option.lstrip("-").replace("-", "_"), *case.names]
    return [x for x in n if x]


def contract_problems(case: Case, r: Result, fix: Path) -> list[str]:
    problems = []
    if r.timed_out:
        problems.append(f"did not finish within {CASE_TIMEOUT_S:g} s (killed)")
    if r.rc != 2:
        problems.append(f"exit code {r.rc}, expected 2")
    lines = r.stderr.splitlines()
    if len(lines) != 1 or not lines[0].strip():
        problems.append(f"stderr has {len(lines)} lines, expected exactly one")
    else:
        line = lines[0]
        if case.config is not None:
            for s in case.config_expect:
                if s not in line:
                    problems.append(f"the error does not contain {s!r}")
        else:
            if not any(n in line for n in _names(case)):
                problems.append(f"the error names none of {_names(case)}")
            value = (case.expect if case.expect is not None else case.value).replace("{FIX}", str(fix))
            shown = (value in line or repr(value) in line) if value else ("''" in line or '""' in line)
            if not shown:
                problems.append(f"the error does not show the value {value!r}")
            if "Traceback" in line:
                problems.append("the error is a traceback")
    if r.stdout:
        problems.append(f"stdout is not empty: {r.stdout[:300]!r}")
    if r.children:
        problems.append(f"started child processes {r.children}")
    if r.files_after != r.files_before:
        new = sorted(set(r.files_after) - set(r.files_before))
        changed = sorted(k for k in r.files_before if r.files_after.get(k) != r.files_before[k])
        problems.append(f"wrote into its working directory: new {new[:8]}, changed {changed[:8]}")
    if r.wall_s >= CASE_TIMEOUT_S:
        problems.append(f"took {r.wall_s:.1f} s")
    return problems


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_value_fails_cleanly(case, results):
    r = results[case.id]
    problems = contract_problems(case, r, results["_fix"])
    assert not problems, (f"spm {' '.join(r.argv)}\n  " + "\n  ".join(problems) +
                          f"\n  stderr ({r.wall_s:.2f} s):\n" + r.stderr[-3000:])


def test_every_option_is_walked():
    """Each option of each subcommand is a flag (skipped), has derived bad values or has table entries."""
    walked = walk()
    uncovered = [f"spm {cmd} {option_name(a)}" for cmd, a, kind in walked if kind == "uncovered"]
    assert not uncovered, f"options without bad values (add them to BAD_VALUES or RANGES): {uncovered}"
    present = {(cmd, option_name(a)) for cmd, a, _ in walked}
    stale = [k for k in (*BAD_VALUES, *RANGES, *EXTRA) if k not in present]
    assert not stale, f"table entries for options that do not exist: {stale}"
    walked_keys = {(c.cmd, c.option) for c in CASES}
    missing = [k for k in present if k not in walked_keys and not any(
        kind == "skip" for cmd, a, kind in walked if (cmd, option_name(a)) == k)]
    assert not missing, f"options with no case: {missing}"
    skipped = {(cmd, option_name(a)) for cmd, a, kind in walked if kind == "skip"}
    assert ("simulate", "--json") in skipped and ("servo", "--autostart") in skipped
