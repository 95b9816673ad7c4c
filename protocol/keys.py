"""Zenoh key expressions of the protocol, all under one validated namespace (default ``"spm"``).

Two systems can share a network (or one test process) by using different namespaces; a
subscriber under one namespace never matches a publisher under another.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from spm_model import OptionError

DEFAULT_NAMESPACE = "spm"
NAMESPACE_MAX_CHARS = 100
# one or more '/'-separated chunks of letters, digits, '_', '-', '.': no wildcards ('*', '**'),
# no '$' (sub-chunk wildcards), no '?'/'#' (selector and config separators), no '@' (admin
# space and verbatim chunks), no empty chunks, no leading or trailing '/'
_CHUNK = r"[A-Za-z0-9_.\-]+"
_NAMESPACE_RE = re.compile(rf"{_CHUNK}(?:/{_CHUNK})*")


def validate_namespace(namespace: str) -> str:
    """Check a key namespace and return it.

    Parameters
    ----------
    namespace : str
        ``/``-separated chunks of ``[A-Za-z0-9_.-]``, at most 100 characters in all.

    Returns
    -------
    str
        ``namespace``, unchanged.

    Raises
    ------
    spm_model.OptionError
        Named ``"namespace"``, when it is not a string, is empty or too long, or contains a
        wildcard or any other character outside the allowed set.
    """
    if not isinstance(namespace, str):
        raise OptionError("namespace", namespace, "must be a string")
    if not namespace or len(namespace) > NAMESPACE_MAX_CHARS:
        raise OptionError("namespace", namespace, f"must have 1..{NAMESPACE_MAX_CHARS} characters")
    if not _NAMESPACE_RE.fullmatch(namespace):
        raise OptionError("namespace", namespace,
                             "must be '/'-separated non-empty chunks of letters, digits, '_', '-', '.' "
                             "(no wildcards '*' or '$', no '?', '#', '@', no empty chunks)")
    return namespace


@dataclass(frozen=True)
class Keys:
    """The protocol's key expressions under ``namespace``.

    Attributes
    ----------
    namespace : str
        Validated with ``validate_namespace`` (``spm_model.OptionError`` if invalid).

    Examples
    --------
    >>> Keys().snapshot
    'spm/dynamics/snapshot'
    >>> Keys("lab2/rig1").alive_servo
    'lab2/rig1/alive/servo'
    """

    namespace: str = DEFAULT_NAMESPACE

    def __post_init__(self):
        validate_namespace(self.namespace)

    @property
    def servo_state(self) -> str:
        """``ServoState``, servo -> dynamics server, every 1 ms."""
        return f"{self.namespace}/servo/state"

    @property
    def snapshot(self) -> str:
        """``DynamicsSnapshot``, dynamics server -> servo, every 2-3 ms."""
        return f"{self.namespace}/dynamics/snapshot"

    @property
    def telemetry(self) -> str:
        """``Telemetry``, servo -> monitors, about 100 Hz."""
        return f"{self.namespace}/servo/telemetry"

    @property
    def control(self) -> str:
        """``RunControl``, launcher -> processes."""
        return f"{self.namespace}/control"

    @property
    def alive_servo(self) -> str:
        """Liveliness token of the servo process."""
        return f"{self.namespace}/alive/servo"

    @property
    def alive_dynamics(self) -> str:
        """Liveliness token of the dynamics server process."""
        return f"{self.namespace}/alive/dynamics"

    @property
    def alive_any(self) -> str:
        """Key expression matching every liveliness token of the namespace (for a liveliness subscriber)."""
        return f"{self.namespace}/alive/*"

    @property
    def everything(self) -> str:
        """Key expression matching every key of the namespace (for monitors and recorders)."""
        return f"{self.namespace}/**"
