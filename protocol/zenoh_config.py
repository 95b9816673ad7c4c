"""The one place that builds Zenoh configurations and opens sessions: loopback-only and no multicast by default.

Rules (``docs/protocol.md`` explains them):

* multicast scouting is off (``scouting/multicast/enabled`` and ``.../listen`` false); turning
  it on needs ``allow_remote=True`` because it sends to a multicast group;
* gossip scouting is off: a peer connects only to the endpoints listed here, never to
  locators other peers advertise; turning it on needs ``allow_remote=True``;
* every listen and connect endpoint is on a loopback address (``127.0.0.0/8``, ``::1``,
  ``localhost``) unless ``allow_remote=True``; the default listens on ``tcp/127.0.0.1:0``, a
  port the OS picks, which ``listening_endpoints`` reads back from the admin space;
* user/password authentication (``transport/auth/usrpwd``) and TLS certificates
  (``transport/link/tls``) are configured here and nowhere else.

``open_session`` re-reads the built configuration and refuses to open a session that breaks
these rules, whatever built it; ``effective_config`` reads back what a session was opened with.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import os
import re
from collections import OrderedDict
from pathlib import Path
from dataclasses import dataclass, field
from typing import Mapping

import zenoh

from spm_model import OptionError

__all__ = [
    "DEFAULT_LISTEN", "PROTOCOLS", "EndpointDiscoveryError", "TlsSettings", "UserPassword", "ZenohSettings",
    "build_config", "effective_config", "is_loopback_endpoint", "listening_endpoints", "open_session",
    "parse_endpoint", "policy_violations", "secure_settings", "security_from_file",
    "write_usrpwd_dictionary",
]

#: Link protocols accepted in endpoints; ``tls`` and ``quic`` need ``ZenohSettings.tls``.
PROTOCOLS = ("tcp", "udp", "tls", "quic")
_SECURE_PROTOCOLS = ("tls", "quic")
DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)
MODES = ("peer", "client")
DEFAULT_MULTICAST_ADDRESS = "224.0.0.224:7446"

_HOSTNAME_RE = re.compile(r"(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9\-]{0,61}[A-Za-z0-9])?"
                          r"(?:\.[A-Za-z0-9](?:[A-Za-z0-9\-]{0,61}[A-Za-z0-9])?)*")
_IFACE_RE = re.compile(r"[A-Za-z0-9_.:\-]{1,32}")
_USER_RE = re.compile(r"[A-Za-z0-9_.@\-]{1,64}")


class EndpointDiscoveryError(RuntimeError):
    """The session's listening endpoints could not be read (admin space disabled, or no answer)."""


# ---------------------------------------------------------------------------------------------
# endpoints


def parse_endpoint(endpoint: str, *, name: str = "endpoint", listen: bool = True) -> tuple[str, str, int]:
    """Split and check a Zenoh endpoint ``<proto>/<host>:<port>``.

    Parameters
    ----------
    endpoint : str
        E.g. ``"tcp/127.0.0.1:0"``, ``"tls/[::1]:7447"``, ``"udp/localhost:7448"``. No
        ``?metadata`` or ``#config`` suffixes (a ``#bind=`` or ``#iface=`` could route the
        link elsewhere than the address shows).
    name : str
        Parameter name used in errors.
    listen : bool
        Port 0 (OS-assigned) is allowed only for listening.

    Returns
    -------
    (protocol, host, port) : tuple[str, str, int]
        ``host`` without IPv6 brackets.

    Raises
    ------
    spm_model.OptionError
        For an unknown protocol, a malformed host or port, a suffix, or a multicast address.
    """
    if not isinstance(endpoint, str):
        raise OptionError(name, endpoint, "must be a string '<proto>/<host>:<port>'")
    if "?" in endpoint or "#" in endpoint:
        raise OptionError(name, endpoint, "no '?metadata' or '#config' suffixes are allowed")
    proto, sep, addr = endpoint.partition("/")
    if not sep or proto not in PROTOCOLS:
        raise OptionError(name, endpoint, f"protocol must be one of {PROTOCOLS} ('<proto>/<host>:<port>')")
    host, sep, port_s = addr.rpartition(":")
    if not sep or not port_s.isdigit() or len(port_s) > 5:
        raise OptionError(name, endpoint, "address must be '<host>:<port>' with a decimal port")
    port = int(port_s)
    if not (0 if listen else 1) <= port <= 65535:
        raise OptionError(name, endpoint, "port must be in 1..65535 (0, OS-assigned, only for listening)")
    if host.startswith("[") and host.endswith("]"):
        try:
            ip = ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise OptionError(name, endpoint, "malformed IPv6 address") from None
        host = host[1:-1]
    else:
        try:
            ip = ipaddress.IPv4Address(host)
        except ValueError:
            ip = None
            if not _HOSTNAME_RE.fullmatch(host) or host.replace(".", "").isdigit():
                raise OptionError(name, endpoint, "host must be an IPv4 address, [IPv6] or a hostname") from None
    if ip is not None and ip.is_multicast:
        raise OptionError(name, endpoint, "multicast addresses are not allowed as endpoints")
    return proto, host, port


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for a well-formed endpoint whose host is a loopback address or ``localhost``.

    Unspecified addresses (``0.0.0.0``, ``[::]``: every interface) are not loopback.
    """
    try:
        _, host, _ = parse_endpoint(endpoint)
    except OptionError:
        return False
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# ---------------------------------------------------------------------------------------------
# settings


def _nonempty_str(name: str, value, limit: int = 4096) -> str:
    if not isinstance(value, str) or not value or len(value) > limit or "\n" in value or "\0" in value:
        raise OptionError(name, value, f"must be a non-empty single-line string of at most {limit} characters")
    return value


@dataclass(frozen=True)
class UserPassword:
    """Zenoh user/password authentication (``transport/auth/usrpwd``).

    A session presents ``user``/``password`` when it opens a link; a session with a
    ``dictionary_file`` accepts incoming links only from users listed there (``user:password``
    per line). The check is a challenge-response (HMAC of the password with a nonce): the
    password is not sent, but the traffic is not encrypted and the accepting side is not
    authenticated to the opening side; use TLS for that.

    Attributes
    ----------
    user : str
        1..64 characters of ``[A-Za-z0-9_.@-]``.
    password : str
        Non-empty, single line; hidden from ``repr``.
    dictionary_file : str or None
        Path of the credentials file (see ``write_usrpwd_dictionary``); required on every
        session that accepts links (listens) and must authenticate its peers.
    """

    user: str
    password: str = field(repr=False)
    dictionary_file: str | None = None

    def __post_init__(self):
        if not isinstance(self.user, str) or not _USER_RE.fullmatch(self.user):
            raise OptionError("auth.user", self.user, "must be 1..64 characters of [A-Za-z0-9_.@-]")
        if not isinstance(self.password, str) or not self.password or "\n" in self.password \
                or "\r" in self.password or len(self.password) > 256:
            raise OptionError("auth.password", "<hidden>",
                                 "must be a non-empty single line of at most 256 characters")
        if self.dictionary_file is not None:
            _nonempty_str("auth.dictionary_file", self.dictionary_file)


@dataclass(frozen=True)
class TlsSettings:
    """TLS certificates (``transport/link/tls``) for ``tls/`` and ``quic/`` endpoints.

    Attributes
    ----------
    root_ca_certificate : str
        PEM file of the CA that signed the peers' certificates.
    certificate, private_key : str or None
        This node's PEM certificate and private key; needed to listen, and to connect when
        ``mutual``. One pair serves both roles.
    mutual : bool
        Mutual TLS (``enable_mtls``): each side verifies the other's certificate.
    verify_name_on_connect : bool
        Check that the listener's certificate names the host connected to (an IP SAN for
        ``127.0.0.1``).
    """

    root_ca_certificate: str
    certificate: str | None = None
    private_key: str | None = None
    mutual: bool = True
    verify_name_on_connect: bool = True

    def __post_init__(self):
        _nonempty_str("tls.root_ca_certificate", self.root_ca_certificate)
        if (self.certificate is None) != (self.private_key is None):
            raise OptionError("tls.certificate", self.certificate, "certificate and private_key go together")
        if self.certificate is not None:
            _nonempty_str("tls.certificate", self.certificate)
            _nonempty_str("tls.private_key", self.private_key)
        if not isinstance(self.mutual, bool) or not isinstance(self.verify_name_on_connect, bool):
            raise OptionError("tls.mutual", self.mutual, "mutual and verify_name_on_connect must be bool")
        if self.mutual and self.certificate is None:
            raise OptionError("tls.certificate", None, "mutual TLS needs this node's certificate and private_key")


@dataclass(frozen=True)
class ZenohSettings:
    """Validated Zenoh session settings; the defaults are loopback-only, no scouting, no auth.

    Attributes
    ----------
    mode : str
        ``"peer"`` (default) or ``"client"`` (connects to a peer or router, never listens).
    listen : tuple[str, ...] or None
        Endpoints to listen on; ``None`` means the mode's default: ``DEFAULT_LISTEN``
        (``tcp/127.0.0.1:0``) for a peer, nothing for a client. Port 0 lets the OS choose.
    connect : tuple[str, ...]
        Endpoints to connect to (real ports, not 0); a client needs at least one.
    allow_remote : bool
        Permit non-loopback endpoints, multicast scouting and gossip. Off by default.
    multicast_scouting : bool
        Enable multicast scouting (needs ``allow_remote``).
    multicast_address : str
        ``"<multicast ip>:<port>"`` for multicast scouting.
    multicast_interface : str
        Interface for multicast scouting, ``"auto"`` or a name.
    gossip : bool
        Enable gossip scouting (needs ``allow_remote``).
    admin_space : bool
        Enable the read-only admin space (``adminspace/enabled``, write permission always
        off). Needed by ``listening_endpoints``; readable by every connected (authenticated) peer.
    auth : UserPassword or None
        User/password authentication.
    tls : TlsSettings or None
        TLS certificates. When set, every endpoint must be ``tls/`` or ``quic/`` and the
        link protocols are restricted to those (no plain TCP can be opened or accepted).
    require_connect : bool
        ``connect/exit_on_failure``: ``open_session`` fails unless every connect endpoint
        is reached within ``connect_timeout_ms``. Otherwise zenoh keeps retrying in the background.
    connect_timeout_ms : int
        ``connect/timeout_ms`` (ms), > 0: how long opening waits for the connect endpoints.
    access_control : dict or None
        zenoh's ``access_control`` section, as ``protocol.credentials.access_control`` builds it
        for a run (role-based deny rules); it needs ``auth`` (the rules match authenticated users).
    """

    mode: str = "peer"
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] = ()
    allow_remote: bool = False
    multicast_scouting: bool = False
    multicast_address: str = DEFAULT_MULTICAST_ADDRESS
    multicast_interface: str = "auto"
    gossip: bool = False
    admin_space: bool = True
    auth: UserPassword | None = None
    tls: TlsSettings | None = None
    require_connect: bool = False
    connect_timeout_ms: int = 2000
    access_control: dict | None = field(default=None, compare=False)

    def __post_init__(self):
        if self.mode not in MODES:
            raise OptionError("mode", self.mode, f"must be one of {MODES}")
        for name in ("allow_remote", "multicast_scouting", "gossip", "admin_space", "require_connect"):
            if not isinstance(getattr(self, name), bool):
                raise OptionError(name, getattr(self, name), "must be bool")
        listen = self.listen
        if listen is None:
            listen = DEFAULT_LISTEN if self.mode == "peer" else ()
        for name, eps in (("listen", listen), ("connect", self.connect)):
            if isinstance(eps, str) or not isinstance(eps, (tuple, list)):
                raise OptionError(name, eps, "must be a tuple of endpoint strings")
            if len(eps) > 16 or len(set(eps)) != len(eps):
                raise OptionError(name, eps, "at most 16 distinct endpoints")
        object.__setattr__(self, "listen", tuple(listen))
        object.__setattr__(self, "connect", tuple(self.connect))
        if self.mode == "client":
            if self.listen:
                raise OptionError("listen", self.listen, "a client does not listen; leave it empty")
            if not self.connect:
                raise OptionError("connect", self.connect, "a client needs at least one endpoint to connect to")
        for name, eps, is_listen in (("listen", self.listen, True), ("connect", self.connect, False)):
            for ep in eps:
                proto, _, _ = parse_endpoint(ep, name=name, listen=is_listen)
                if not self.allow_remote and not is_loopback_endpoint(ep):
                    raise OptionError(name, ep, "must be on a loopback address (127.0.0.0/8, [::1], localhost) "
                                                   "unless allow_remote=True")
                if self.tls is None and proto in _SECURE_PROTOCOLS:
                    raise OptionError(name, ep, f"{proto}/ endpoints need tls=TlsSettings(...)")
                if self.tls is not None and proto not in _SECURE_PROTOCOLS:
                    raise OptionError(name, ep, "with TLS configured every endpoint must be tls/ or quic/")
                if self.tls is not None and is_listen and self.tls.certificate is None:
                    raise OptionError("tls.certificate", None,
                                         "listening on TLS needs a certificate and private_key")
        if self.multicast_scouting:
            if not self.allow_remote:
                raise OptionError("multicast_scouting", True, "sends to a multicast group: needs allow_remote=True")
            host, sep, port = str(self.multicast_address).rpartition(":")
            try:
                ok = bool(sep) and port.isdigit() and 0 < int(port) < 65536 and \
                    ipaddress.ip_address(host.strip("[]")).is_multicast
            except ValueError:
                ok = False
            if not ok:
                raise OptionError("multicast_address", self.multicast_address, "must be '<multicast ip>:<port>'")
            if self.multicast_interface != "auto" and not _IFACE_RE.fullmatch(str(self.multicast_interface)):
                raise OptionError("multicast_interface", self.multicast_interface, "'auto' or an interface name")
        if self.gossip and not self.allow_remote:
            raise OptionError("gossip", True, "gossip may connect to advertised non-loopback locators: "
                                                 "needs allow_remote=True")
        if self.auth is not None and not isinstance(self.auth, UserPassword):
            raise OptionError("auth", self.auth, "must be a UserPassword or None")
        if self.tls is not None and not isinstance(self.tls, TlsSettings):
            raise OptionError("tls", self.tls, "must be a TlsSettings or None")
        if isinstance(self.connect_timeout_ms, bool) or not isinstance(self.connect_timeout_ms, int) \
                or not 0 < self.connect_timeout_ms <= 600_000:
            raise OptionError("connect_timeout_ms", self.connect_timeout_ms, "must be an int in 1..600000 (ms)")
        if self.access_control is not None:
            if not isinstance(self.access_control, dict) or self.access_control.get("enabled") is not True:
                raise OptionError("access_control", self.access_control, "must be an enabled zenoh access_control "
                                                                         "section (protocol.credentials)")
            if self.auth is None and self.tls is None:
                raise OptionError("access_control", "<rules>", "matches authenticated users: needs auth or tls")


def write_usrpwd_dictionary(path: str | os.PathLike, credentials: Mapping[str, str]) -> str:
    """Write a zenoh user/password dictionary file (``user:password`` lines), readable by the owner only.

    Parameters
    ----------
    path : str or os.PathLike
        File to create or replace.
    credentials : Mapping[str, str]
        User name -> password; each pair is validated like ``UserPassword``.

    Returns
    -------
    str
        The path, for ``UserPassword(dictionary_file=...)``.
    """
    if not credentials:
        raise OptionError("credentials", {}, "at least one user")
    lines = []
    for user, password in credentials.items():
        UserPassword(user, password)
        lines.append(f"{user}:{password}\n")
    path = os.fspath(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.writelines(lines)
    return path


# ---------------------------------------------------------------------------------------------
# configuration


def _require_file(name: str, path: str) -> None:
    if not os.path.isfile(path):
        raise OptionError(name, path, "file not found")


def build_config(settings: ZenohSettings | None = None) -> zenoh.Config:
    """Build the ``zenoh.Config`` for ``settings`` (the defaults when ``None``).

    Starts from ``zenoh.Config()`` (never from ``ZENOH_CONFIG`` or a file) and sets every
    key these rules depend on explicitly.

    Raises
    ------
    spm_model.OptionError
        If a certificate, key or dictionary file does not exist.
    """
    s = settings if settings is not None else ZenohSettings()
    c = zenoh.Config()

    def put(key, value):
        c.insert_json5(key, json.dumps(value))

    put("mode", s.mode)
    put("listen/endpoints", list(s.listen))
    put("listen/exit_on_failure", True)
    put("connect/endpoints", list(s.connect))
    put("connect/exit_on_failure", s.require_connect)
    put("connect/timeout_ms", s.connect_timeout_ms)
    put("scouting/multicast/enabled", s.multicast_scouting)
    put("scouting/multicast/listen", s.multicast_scouting)
    if s.multicast_scouting:
        put("scouting/multicast/address", s.multicast_address)
        put("scouting/multicast/interface", s.multicast_interface)
    put("scouting/gossip/enabled", s.gossip)
    put("adminspace/enabled", s.admin_space)
    put("adminspace/permissions", {"read": True, "write": False})
    if s.auth is not None:
        put("transport/auth/usrpwd/user", s.auth.user)
        put("transport/auth/usrpwd/password", s.auth.password)
        if s.auth.dictionary_file is not None:
            _require_file("auth.dictionary_file", s.auth.dictionary_file)
            put("transport/auth/usrpwd/dictionary_file", s.auth.dictionary_file)
    if s.access_control is not None:
        put("access_control", s.access_control)
    if s.tls is not None:
        t = s.tls
        _require_file("tls.root_ca_certificate", t.root_ca_certificate)
        put("transport/link/protocols", list(_SECURE_PROTOCOLS))
        put("transport/link/tls/root_ca_certificate", t.root_ca_certificate)
        put("transport/link/tls/enable_mtls", t.mutual)
        put("transport/link/tls/verify_name_on_connect", t.verify_name_on_connect)
        if t.certificate is not None:
            _require_file("tls.certificate", t.certificate)
            _require_file("tls.private_key", t.private_key)
            put("transport/link/tls/listen_certificate", t.certificate)
            put("transport/link/tls/listen_private_key", t.private_key)
            if t.mutual:
                put("transport/link/tls/connect_certificate", t.certificate)
                put("transport/link/tls/connect_private_key", t.private_key)
    return c


#: Configuration paths ``effective_config`` reads back.
_EFFECTIVE_KEYS = (
    "mode", "listen/endpoints", "listen/exit_on_failure", "connect/endpoints", "connect/exit_on_failure",
    "connect/timeout_ms", "scouting/multicast/enabled", "scouting/multicast/listen", "scouting/multicast/address",
    "scouting/gossip/enabled", "adminspace/enabled", "adminspace/permissions", "transport/auth/usrpwd/user",
    "transport/auth/usrpwd/password", "transport/auth/usrpwd/dictionary_file", "transport/link/protocols",
    "transport/link/tls/root_ca_certificate", "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_certificate", "transport/link/tls/enable_mtls",
    "transport/link/tls/verify_name_on_connect", "access_control/enabled", "access_control/default_permission",
)
# sessions opened by open_session, by zenoh id: their configuration as read back before opening
_OPENED: "OrderedDict[str, tuple[dict, bool]]" = OrderedDict()
_OPENED_MAX = 256


def _read_config(c: zenoh.Config) -> dict:
    out = {}
    for key in _EFFECTIVE_KEYS:
        try:
            v = json.loads(c.get_json(key))
        except Exception:  # noqa: BLE001 - a key this zenoh version does not know
            v = None
        if key == "transport/auth/usrpwd/password" and v is not None:
            v = "<hidden>"
        out[key] = v
    mode = out["mode"] or "peer"
    for key in ("listen/endpoints", "connect/endpoints"):
        v = out[key]
        if isinstance(v, dict):  # mode-dependent form: {"router": [...], "peer": [...]}
            v = v.get(mode, [])
        out[key] = list(v or [])
    return out


def effective_config(session_or_config) -> dict:
    """Read back the configuration of a ``zenoh.Config`` or of a session opened by ``open_session``.

    Parameters
    ----------
    session_or_config : zenoh.Config or zenoh.Session
        A session must have been opened by ``open_session`` (zenoh-python sessions do not
        expose their configuration; ``open_session`` records it, read back with
        ``Config.get_json``, under the session's zenoh id).

    Returns
    -------
    dict
        Flat ``{config path: value}`` for the keys that matter here (``"mode"``,
        ``"listen/endpoints"``, ``"connect/endpoints"``, ``"scouting/multicast/enabled"``,
        ``"scouting/gossip/enabled"``, ``"adminspace/enabled"``, auth and TLS keys; the
        password shown as ``"<hidden>"``). For a session also ``"zid"`` and, when its admin
        space is enabled, ``"locators"``: the endpoints it actually listens on.

    Raises
    ------
    LookupError
        For a session not opened by ``open_session``.
    TypeError
        For anything else.
    """
    if isinstance(session_or_config, zenoh.Config):
        return _read_config(session_or_config)
    if isinstance(session_or_config, zenoh.Session):
        zid = str(session_or_config.info.zid())
        if zid not in _OPENED:
            raise LookupError(f"session {zid} was not opened by protocol.zenoh_config.open_session")
        cfg, admin = _OPENED[zid]
        out = dict(cfg)
        out["zid"] = zid
        if admin and not session_or_config.is_closed():
            out["locators"] = listening_endpoints(session_or_config)
        return out
    raise TypeError(f"expected zenoh.Config or zenoh.Session, got {type(session_or_config).__name__}")


def policy_violations(effective: dict, allow_remote: bool = False) -> list[str]:
    """The ways an ``effective_config`` dict breaks the loopback/no-scouting rules (empty when it complies).

    Parameters
    ----------
    effective : dict
        From ``effective_config``.
    allow_remote : bool
        Whether non-loopback endpoints, multicast and gossip were explicitly allowed.
    """
    bad = []
    if allow_remote:
        return bad
    if effective.get("scouting/multicast/enabled") is not False:
        bad.append(f"scouting/multicast/enabled is {effective.get('scouting/multicast/enabled')!r}, not false")
    if effective.get("scouting/gossip/enabled") is not False:
        bad.append(f"scouting/gossip/enabled is {effective.get('scouting/gossip/enabled')!r}, not false")
    for key in ("listen/endpoints", "connect/endpoints", "locators"):
        for ep in effective.get(key) or []:
            if not is_loopback_endpoint(ep):
                bad.append(f"{key}: {ep} is not a loopback endpoint")
    return bad


#: When set to a file path, ``open_session`` appends each opened session's effective configuration
#: (``effective_config``, with its real locators, pid and command) as one JSON line.
CONFIG_LOG_ENV = "SPM_ZENOH_CONFIG_LOG"


def open_session(settings: ZenohSettings | None = None) -> zenoh.Session:
    """Open a Zenoh session from ``settings`` (the loopback-only defaults when ``None``).

    The configuration is built by ``build_config``, read back and checked with
    ``policy_violations`` before opening, and recorded for ``effective_config``.

    Returns
    -------
    zenoh.Session
        Close it with ``session.close()`` (or use it as a context manager).

    Raises
    ------
    spm_model.OptionError
        If the settings are invalid or a file they name is missing.
    RuntimeError
        If the built configuration breaks the rules (a bug in this module).
    zenoh.ZError
        If zenoh cannot open it: a listen endpoint cannot be bound, or ``require_connect``
        and a connect endpoint was not reached in time.
    """
    s = settings if settings is not None else ZenohSettings()
    config = build_config(s)
    eff = _read_config(config)
    bad = policy_violations(eff, s.allow_remote)
    if bad:
        raise RuntimeError("refusing to open a zenoh session: " + "; ".join(bad))
    session = zenoh.open(config)
    _OPENED[str(session.info.zid())] = (eff, s.admin_space)
    while len(_OPENED) > _OPENED_MAX:
        _OPENED.popitem(last=False)
    log = os.environ.get(CONFIG_LOG_ENV)
    if log:  # audit trail: every session any process opens, as it is really configured
        entry = dict(effective_config(session))
        entry.update({"pid": os.getpid(), "argv0": " ".join(os.sys.argv[:3]), "allow_remote": s.allow_remote})
        with open(log, "a") as f:
            f.write(json.dumps(entry, default=str) + "\n")
    return session


def listening_endpoints(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """The endpoints a session actually listens on, with OS-assigned ports filled in.

    Reads the session's own admin-space entry ``@/<zid>/<mode>`` (its ``"locators"``), so
    after listening on ``tcp/127.0.0.1:0`` this returns e.g. ``["tcp/127.0.0.1:40123"]``.

    Parameters
    ----------
    session : zenoh.Session
        Opened with the admin space enabled (``ZenohSettings.admin_space``, the default).
    timeout_s : float
        Query timeout (s); the local admin space answers in well under a millisecond.

    Returns
    -------
    list[str]
        Locators; empty for a session that does not listen (a client).

    Raises
    ------
    EndpointDiscoveryError
        If the admin space does not answer (disabled) or answers something unreadable.
    """
    zid = str(session.info.zid())
    found = None
    for reply in session.get(f"@/{zid}/*", timeout=timeout_s):
        if reply.ok is None:
            continue
        key = str(reply.ok.key_expr)
        if key.rsplit("/", 1)[-1] not in ("peer", "client", "router"):
            continue
        try:
            info = json.loads(reply.ok.payload.to_bytes())
            found = [str(x) for x in info.get("locators") or []]
        except (ValueError, AttributeError, TypeError) as e:
            raise EndpointDiscoveryError(f"unreadable admin space entry {key}: {e}") from None
    if found is None:
        raise EndpointDiscoveryError(f"no admin space answer for @/{zid}/*: open the session with admin_space=True")
    return found


def security_from_file(path: str | os.PathLike | None, role: str | None = None,
                       option: str = "--auth-file") -> tuple[UserPassword | None, TlsSettings | None]:
    """A role's authentication from a run's credentials file (``protocol.credentials``): ``(usrpwd, tls)``.

    ``None`` (no file) means no authentication. ``role`` (``servo``, ``dynamics``, ``launcher``,
    ``monitor``) picks the user; every session also gets the dictionary of all the run's users,
    so that it accepts the run's other roles and nobody else.
    """
    if path is None:
        return None, None
    from .credentials import load_credentials

    creds = load_credentials(path, option)
    if role is None:
        raise OptionError("role", None, "a session opened with a credentials file needs its role")
    auth = UserPassword(role, creds.password(role), creds.dictionary_file)
    try:
        tls = TlsSettings(**creds.tls) if creds.tls is not None else None
    except TypeError as e:
        raise OptionError(option, str(path), f"tls has unknown or missing fields ({e})") from None
    return auth, tls


def secure_settings(path: str | os.PathLike | None, role: str | None = None, namespace: str | None = None,
                    **fields) -> ZenohSettings:
    """``ZenohSettings(**fields)`` for ``role`` with the run's credentials ``path`` and access control applied.

    With a credentials file: the role's user/password and the dictionary of all the run's users
    (``security_from_file``), and, when ``namespace`` is given, zenoh's access control for it
    (``protocol.credentials.access_control``: the role-based deny rules). With TLS in the file,
    ``tcp/`` listen and connect endpoints become ``tls/`` (same host and port; the mode's default
    listen endpoint too), so the launcher's loopback defaults work unchanged, and ``tls/``
    endpoints learnt from another process's ready line validate. ``path`` None: no authentication.

    Raises
    ------
    spm_model.OptionError
        For an unreadable, malformed or group/world-readable credentials file, or an unknown role.
    """
    auth, tls = security_from_file(path, role)
    if auth is None and tls is None:
        return ZenohSettings(**fields)
    listen = fields.get("listen")
    if listen is None:
        listen = DEFAULT_LISTEN if fields.get("mode", "peer") == "peer" else ()

    def conv(eps):
        if isinstance(eps, str):  # not a tuple: left for ZenohSettings to refuse
            return eps
        return tuple(("tls/" + e[4:]) if tls is not None and isinstance(e, str) and e.startswith("tcp/") else e
                     for e in eps)

    acl = None
    if namespace is not None:
        from .credentials import access_control
        from .keys import validate_namespace

        acl = access_control(validate_namespace(namespace))
    return ZenohSettings(**{**fields, "auth": auth, "tls": tls, "listen": conv(listen),
                            "connect": conv(fields.get("connect", ())), "access_control": acl})
