"""The dynamics server's command line, light to import (``spm dynamics-server --help`` needs no numpy)."""

from __future__ import annotations

import argparse

CONFIG_NAME = "server_config.json"
DESCRIPTION = "The dynamics server: forward kinematics and M, V, G from the servo's states, published asynchronously."


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="python -m dynamics_server", description=DESCRIPTION)
    p.add_argument("--config", default=None, metavar="FILE",
                   help=f"JSON configuration (the keys of ServerConfig; spm launch writes RUN_DIR/{CONFIG_NAME}); "
                        "the options below override it")
    p.add_argument("--namespace", default=None, help="key-expression namespace (default spm)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint to listen on (default tcp/127.0.0.1:0: loopback, OS-chosen port)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint to connect to")
    p.add_argument("--timing", default=None, help="pc:A:B (default pc:2:3), pc-normal:MEAN:SD, period:P, fast (ms)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--publish-delay", default=None, help="injected publish delay: none, const:D, uniform:A:B, "
                                                          "normal:MEAN:SD (ms)")
    p.add_argument("--drop-probability", type=float, default=None, help="probability of dropping a snapshot")
    p.add_argument("--extra-compute", default=None, help="injected extra compute time per cycle (same forms)")
    p.add_argument("--server-id", default=None)
    p.add_argument("--run-dir", default=None, help="write dynamics_server.json (statistics) here on exit")
    p.add_argument("--auth-file", default=None, help="JSON security settings: zenoh user/password (usrpwd) and/or "
                                                     "TLS certificates (docs/security.md)")
    p.add_argument("--allow-remote", action="store_true", default=None,
                   help="permit non-loopback endpoints (multi-host use)")
    p.add_argument("--no-auth", action="store_true", default=None,
                   help="run without credentials (still loopback only): every local process could then join")
    p.add_argument("--run-id", type=int, default=None, help="the run served (states and run control of other runs "
                                                            "are refused and counted)")
    return p
