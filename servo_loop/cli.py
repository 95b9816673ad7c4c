"""The servo process's command line, light to import (``spm servo --help`` needs no numpy)."""

from __future__ import annotations

import argparse

CONFIG_NAME = "servo_config.json"
DESCRIPTION = "The servo process: the 1 ms loop against the drive, fed by the dynamics server's snapshots."


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="python -m servo_loop", description=DESCRIPTION)
    p.add_argument("--run-dir", required=True, help="run directory: servo_config.json in, record and servo.json out")
    p.add_argument("--config", default=None, help=f"configuration file (default RUN_DIR/{CONFIG_NAME})")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint of the dynamics server (overrides the configuration)")
    p.add_argument("--namespace", default=None, help="key-expression namespace (overrides the configuration)")
    p.add_argument("--drive", default=None, metavar="NAME|module:callable",
                   help="the drive factory (overrides the configuration's run.drive; default simulated)")
    p.add_argument("--autostart", action="store_true",
                   help="start when the dynamics server is alive instead of waiting for a launcher's start")
    p.add_argument("--auth-file", default=None, help="the run's credentials file (spm credentials DIR makes one; "
                                                     "overrides the configuration's auth_file)")
    p.add_argument("--no-auth", action="store_true", help="run without credentials (still loopback only): any "
                                                          "local process could then join")
    return p
