"""Per-run credentials and the access-control rules of a run: who may be on the bus, and who may say what.

A run's credentials are one JSON file (mode 0600, in a 0700 directory) naming a fresh random
password for each role, and the zenoh user/password dictionary beside it (also 0600):

* ``servo``: the servo process: publishes servo states, telemetry and its liveliness token;
* ``dynamics``: the dynamics server: publishes snapshots and its liveliness token;
* ``launcher``: ``spm launch``'s control session: publishes run control;
* ``monitor``: ``spm monitor`` and other readers: publishes nothing.

Every session of the run presents its role's user and password (zenoh ``usrpwd``: a
challenge-response, the password never travels), and every listening session accepts only
the users of the dictionary: a process without the run's credentials cannot connect at all.

:func:`access_control` gives zenoh's ``access_control`` configuration for a namespace: each
role is denied, by zenoh itself, every publication (``put``, ``delete``) and liveliness token
on the other roles' keys, and the monitor every publication. User/password authenticates the
*connecting* side to the *accepting* one only, so a node knows the role of the peers that
connected to it; the links it opened itself go to endpoints it was given (a ready line, a
configuration) and carry no role: ``default_permission`` is ``allow`` for those, and every
authenticated role meets its deny rules. ``docs/security.md`` has the threat model.

File format (``"kind": "spm-credentials"``, ``"version": 1``)::

    {"kind": "spm-credentials", "version": 1,
     "users": {"servo": "...", "dynamics": "...", "launcher": "...", "monitor": "..."},
     "dictionary_file": "users.txt",        # relative to this file's directory
     "tls": {...}}                           # optional: protocol.zenoh_config.TlsSettings fields
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from spm_model import OptionError

__all__ = ["ROLES", "KIND", "Credentials", "create_credentials", "load_credentials", "access_control",
           "role_keys", "check_private"]

ROLES = ("servo", "dynamics", "launcher", "monitor")
KIND = "spm-credentials"
VERSION = 1
FILE_NAME = "credentials.json"
DICTIONARY_NAME = "users.txt"
_PASSWORD_BYTES = 24  # 192 bits from the OS CSPRNG, url-safe (no ':' or newline for the dictionary)


@dataclass(frozen=True)
class Credentials:
    """A run's credentials, as read from its file (passwords hidden from ``repr``)."""

    path: str
    dictionary_file: str
    users: Mapping[str, str]
    tls: Mapping | None = None

    def __repr__(self) -> str:
        return f"Credentials({self.path!r}, roles={sorted(self.users)})"

    def password(self, role: str) -> str:
        if role not in self.users:
            raise OptionError("role", role, f"must be one of {', '.join(sorted(self.users))} (the credentials' roles)")
        return self.users[role]


def _private_write(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)  # also when the file existed with wider permissions


def create_credentials(directory: str | os.PathLike, tls: Mapping | None = None) -> Path:
    """Fresh credentials for every role in ``directory`` (created 0700): returns the credentials file (0600).

    ``tls``: ``TlsSettings`` fields to carry along (two-host set-ups); None for loopback runs.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    users = {role: secrets.token_urlsafe(_PASSWORD_BYTES) for role in ROLES}
    _private_write(d / DICTIONARY_NAME, "".join(f"{u}:{p}\n" for u, p in users.items()))
    doc = {"kind": KIND, "version": VERSION, "users": users, "dictionary_file": DICTIONARY_NAME}
    if tls is not None:
        doc["tls"] = dict(tls)
    path = d / FILE_NAME
    _private_write(path, json.dumps(doc, indent=1) + "\n")
    return path


def check_private(option: str, p: Path) -> None:
    mode = p.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise OptionError(option, str(p), f"must be readable by its owner only (mode {stat.S_IMODE(mode):04o}; "
                                          "chmod 600): it holds the run's passwords")


def load_credentials(path: str | os.PathLike, option: str = "--auth-file") -> Credentials:
    """Read and check a credentials file: its format, every role's password, the dictionary, their modes."""
    p = Path(path)
    if not p.is_file():
        raise OptionError(option, str(path), "must be an existing credentials file (spm credentials DIR makes one)")
    check_private(option, p)
    try:
        d = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise OptionError(option, str(path), f"must be a readable JSON credentials file ({e})") from None
    if not isinstance(d, dict) or d.get("kind") != KIND or d.get("version") != VERSION:
        raise OptionError(option, str(path), f'must be a credentials file ({{"kind": "{KIND}", "version": '
                                             f'{VERSION}, ...}}, written by spm credentials or spm launch)')
    unknown = set(d) - {"kind", "version", "users", "dictionary_file", "tls"}
    if unknown:
        raise OptionError(option, str(path), f"has unknown keys {sorted(unknown)}")
    users = d.get("users")
    if not isinstance(users, dict) or set(users) != set(ROLES) or not all(
            isinstance(v, str) and v and ":" not in v and "\n" not in v for v in users.values()):
        raise OptionError(option, str(path), f"users must give a password (no ':' or newline) to each of {ROLES}")
    dict_name = d.get("dictionary_file")
    if not isinstance(dict_name, str) or not dict_name:
        raise OptionError(option, str(path), "dictionary_file must name the user:password dictionary")
    dict_path = (p.parent / dict_name) if not os.path.isabs(dict_name) else Path(dict_name)
    if not dict_path.is_file():
        raise OptionError(option, str(path), f"its dictionary_file {str(dict_path)!r} does not exist")
    check_private(option, dict_path)
    tls = d.get("tls")
    if tls is not None and not isinstance(tls, dict):
        raise OptionError(option, str(path), "tls must be an object of TlsSettings fields")
    if tls is not None and isinstance(tls.get("private_key"), str) and Path(tls["private_key"]).is_file():
        check_private(option, Path(tls["private_key"]))  # the node's TLS key: as private as the passwords
    return Credentials(str(p), str(dict_path), dict(users), tls)


def check_auth_options(auth_file, no_auth: bool, who: str, file_param: str, no_auth_param: str,
                       no_auth_form: str) -> None:
    """A process's credentials options, before anything starts: the file loaded and checked (format, owner-only
    modes), or ``no_auth``; not neither, not both.

    ``who``: the process, for the message ("the servo"); ``file_param`` / ``no_auth_param``: how its
    configuration names the two options ("--auth-file" or "auth_file"); ``no_auth_form``: how to give
    ``no_auth`` there ("--no-auth" or '"no_auth": true').
    """
    if auth_file is not None:
        load_credentials(auth_file, file_param)
    if auth_file is None and not no_auth:
        raise OptionError(file_param, None, f"{who} needs the run's credentials file (spm credentials DIR makes one; "
                                            f"spm launch passes its own), or {no_auth_form}")
    if auth_file is not None and no_auth:
        raise OptionError(no_auth_param, True, f"contradicts {file_param}: give one of them")


def role_keys(namespace: str) -> dict[str, list[str]]:
    """The key expressions each role alone may publish on (and declare liveliness tokens on), under ``namespace``."""
    ns = namespace
    return {
        "servo": [f"{ns}/servo/state", f"{ns}/servo/telemetry", f"{ns}/alive/servo"],
        "dynamics": [f"{ns}/dynamics/snapshot", f"{ns}/alive/dynamics"],
        "launcher": [f"{ns}/control"],
        "monitor": [],
    }


def access_control(namespace: str) -> dict:
    """zenoh's ``access_control`` configuration for a run under ``namespace`` (see the module docstring).

    For each authenticated role, one deny rule on ingress: ``put``, ``delete`` and
    ``liveliness_token`` on every key of the namespace that is not the role's own. The
    default permission is ``allow``: declarations and queries flow freely, and links this node
    opened itself (whose peer has no authenticated role) are not filtered.
    """
    keys = role_keys(namespace)
    rules, policies, subjects = [], [], []
    for role in ROLES:
        others = [k for r, ks in keys.items() if r != role for k in ks]
        if not keys[role]:
            others = [f"{namespace}/**"]  # a role with nothing of its own publishes nothing
        rules.append({"id": f"deny-{role}", "messages": ["put", "delete", "liveliness_token"], "flows": ["ingress"],
                      "permission": "deny", "key_exprs": others})
        subjects.append({"id": role, "usernames": [role]})
        policies.append({"id": f"policy-{role}", "rules": [f"deny-{role}"], "subjects": [role]})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects,
            "policies": policies}
