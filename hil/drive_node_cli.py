"""The command line of ``spm drive-node`` / ``python -m hil.drive_node`` (light: ``spm --help`` builds it)."""

from __future__ import annotations

import argparse

from servo_loop.fieldbus import transport as T


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--interface", default=T.DEFAULT_INTERFACE, choices=T.INTERFACES, help="python-can interface")
    p.add_argument("--channel", default=None, help="bus channel (default: the interface's; udp_multicast: a group)")
    p.add_argument("--bitrate", default="1000000", help="bit rate, bit/s (CiA 301 rates)")
    p.add_argument("--netns", default=None, help=f"network namespace of udp_multicast (default {T.DEFAULT_NETNS})")
    p.add_argument("--port", default=str(T.DEFAULT_UDP_PORT), help="UDP port of udp_multicast")
    p.add_argument("--node-id", default="2", help="CANopen node id of the six-axis device (1..127)")
    p.add_argument("--run-dir", default=None, help="write the truth record, the ring and the events here")
    p.add_argument("--disturbance", default="forces", help="the plant's disturbance (as spm simulate)")
    p.add_argument("--payload-error", default="0", help="the plant's payload is (1 + this) x nominal")
    p.add_argument("--inject-at", default=None, help="raise --inject-code this many seconds after the first SYNC")
    p.add_argument("--inject-code", default="0x8611", help="the EMCY code to inject (default 0x8611 following error)")
    p.add_argument("--duration", default=None, help="stop by itself after this many seconds")
    p.add_argument("--rt-priority", default="0", help="SCHED_FIFO priority of the node (1..99; 0: normal, default). "
                   "The loop blocks in select between frames, so it cannot starve the machine")
    p.add_argument("--cpu", default=None, help="run the node on this CPU only (default: wherever the kernel puts it)")
    p.add_argument("--control", action="store_true", help="read rig commands (reset, quit) on standard input")
