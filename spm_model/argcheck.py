"""Argument checks shared by every configuration in the project (after spatialmath's ``argcheck``).

Each check takes the parameter's ``name`` and ``value`` and either returns the value
normalised (a float, an int, a tuple) or raises a :class:`spm_model.errors.ValidationError`
subclass (``error=OptionError`` by default; model classes pass ``ParameterError``) whose one-line
message names the parameter, the value and what is allowed. Booleans are never numbers here.

:func:`parse_spec` is the one parser of the ``kind:A:B`` option strings (``--staleness
pc:2:3``, ``--dynamics-timing period:2``, ``--publish-delay uniform:1:3``,
``--trajectory aggressive:0.6``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from .errors import OptionError, ValidationError

__all__ = ["real", "integer", "boolean", "one_of", "text", "endpoints_list", "directory_path", "existing_file",
           "interval_text", "parse_spec", "Spec"]


def interval_text(lo: float | None, hi: float | None, lo_open: bool = False, hi_open: bool = False,
                  unit: str = "") -> str:
    """``"(0, 86400] s"``, ``">= 0 ms"``, ``"<= 1"``: an interval as the error messages write it."""
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}{u}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}{u}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi:g}{u}"
    return f"any finite number{u}"


def _is_number(v) -> bool:
    if isinstance(v, bool):
        return False
    try:
        import numpy as np

        if isinstance(v, np.bool_):
            return False
        return isinstance(v, (int, float, np.integer, np.floating))
    except ImportError:  # pragma: no cover - numpy is a dependency
        return isinstance(v, (int, float))


def real(name: str, value, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
         hi_open: bool = False, unit: str = "", what: str = "a number", allow_inf: bool = False,
         error: type[ValidationError] = OptionError) -> float:
    """A real number in an interval; returns it as a ``float``.

    ``allow_inf``: ``+inf`` is accepted (an "unlimited" setting) when the interval's upper end
    is open-ended (``hi`` None).
    """
    allowed = f"must be {what} in {interval_text(lo, hi, lo_open, hi_open, unit)}" if lo is not None and \
        hi is not None else f"must be {what} {interval_text(lo, hi, lo_open, hi_open, unit)}"
    if not _is_number(value):
        raise error(name, value, allowed)
    v = float(value)
    if math.isnan(v) or (math.isinf(v) and not (allow_inf and v > 0 and hi is None)):
        raise error(name, value, allowed)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise error(name, value, allowed)
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise error(name, value, allowed)
    return v


def integer(name: str, value, lo: int | None = None, hi: int | None = None, *, unit: str = "",
            error: type[ValidationError] = OptionError) -> int:
    """An integer in ``[lo, hi]`` (not a bool, not a float with an integral value); returns an ``int``."""
    ok = _is_number(value) and not isinstance(value, float)
    try:
        import numpy as np

        ok = ok and not isinstance(value, np.floating)
    except ImportError:  # pragma: no cover
        pass
    allowed = f"must be an integer {'in ' if lo is not None and hi is not None else ''}" \
              f"{interval_text(lo, hi, unit=unit)}".rstrip()
    if not ok:
        raise error(name, value, allowed)
    v = int(value)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise error(name, value, allowed)
    return v


def boolean(name: str, value, *, error: type[ValidationError] = OptionError) -> bool:
    """``True`` or ``False`` (numpy bools too), nothing else."""
    try:
        import numpy as np

        if isinstance(value, np.bool_):
            return bool(value)
    except ImportError:  # pragma: no cover
        pass
    if not isinstance(value, bool):
        raise error(name, value, "must be true or false")
    return value


def one_of(name: str, value, choices: Iterable, *, error: type[ValidationError] = OptionError):
    """One of ``choices`` (compared with ``==``, so strings stay strings)."""
    choices = tuple(choices)
    if isinstance(value, bool) or value not in choices:
        raise error(name, value, f"must be one of {', '.join(str(c) for c in choices)}")
    return value


def text(name: str, value, *, min_chars: int = 0, max_chars: int = 4096, single_line: bool = True,
         error: type[ValidationError] = OptionError) -> str:
    """A string of ``min_chars..max_chars`` characters (one line, no NUL, by default)."""
    if not isinstance(value, str) or not min_chars <= len(value) <= max_chars or "\0" in value or \
            (single_line and ("\n" in value or "\r" in value)):
        line = "single-line " if single_line else ""
        raise error(name, value, f"must be a {line}string of {min_chars}..{max_chars} characters")
    return value


def endpoints_list(name: str, value, *, error: type[ValidationError] = OptionError) -> tuple[str, ...]:
    """A list or tuple of strings, returned as a tuple (the endpoints themselves are checked by ``protocol``)."""
    if isinstance(value, str) or not isinstance(value, (tuple, list)) or not all(isinstance(e, str) for e in value):
        raise error(name, value, "must be a list of endpoint strings")
    return tuple(value)


def directory_path(name: str, value, *, error: type[ValidationError] = OptionError) -> str | None:
    """A directory to write into, created later if missing: refuse what could not be written, before anything runs.

    Refused: a non-path, an existing file, a file on its path, and a directory this user cannot
    write into (the directory itself if it exists, else its deepest existing ancestor, where it
    would be created). Writability is tried, not inferred from permission bits (root, read-only
    mounts, ``/proc``): an empty directory is made there and removed at once, so a refusal
    leaves nothing behind and an acceptance leaves the directory as it was.

    Parameters
    ----------
    name : str
        The option (``"--out"``).
    value : str, Path or None
        The path; ``None`` or ``""`` (not given) pass through as ``None``.
    error : type
        The ValidationError subclass raised.

    Returns
    -------
    str or None
        The path as given (a string).
    """
    if value is None or value == "":
        return None
    if not isinstance(value, (str, Path)):
        raise error(name, value, "must be a directory path")
    p = Path(value)
    if p.exists() and not p.is_dir():
        raise error(name, str(value), "must be a directory, not an existing file")
    target = p if p.is_dir() else None
    if target is None:
        for parent in p.parents:
            if parent.exists():
                if not parent.is_dir():
                    raise error(name, str(value), f"must be a directory path ({str(parent)!r} is a file)")
                target = parent
                break
    if target is not None:
        import os
        import tempfile

        try:
            os.rmdir(tempfile.mkdtemp(prefix=".spm-write-check-", dir=target))
        except OSError as e:
            where = "it" if target == p else f"{str(target)!r}, where it would be created"
            raise error(name, str(value), f"must be a directory this user can write into; nothing can be created in "
                                          f"{where} ({e.strerror or type(e).__name__})") from None
    return str(value)


def existing_file(name: str, value, what: str = "an existing file", *,
                  error: type[ValidationError] = OptionError) -> str:
    """The path of an existing regular file."""
    if not isinstance(value, (str, Path)) or not Path(value).is_file():
        raise error(name, value if not isinstance(value, Path) else str(value), f"must be {what}")
    return str(value)


class Spec:
    """The grammar of one ``kind:A:B`` option: its kinds, their numeric arguments and the help text.

    Parameters
    ----------
    option : str
        The option's name for errors (``"--staleness"``).
    forms : mapping of str to sequence of str
        For each kind, the names of its numeric arguments (``{"pc": ("A", "B"), "none": ()}``);
        names in square brackets are optional trailing ones (``("A", "B", "[T]")``: two or three).
    help : str
        What is allowed, as a phrase (``"must be none, const:D, ... (ms, 0 <= A <= B)"``).
    path_kinds : sequence of str
        Kinds whose single argument is free text (a path) rather than numbers (``trace:RUN_DIR``).
    """

    def __init__(self, option: str, forms: Mapping[str, Sequence[str]], help: str, path_kinds: Sequence[str] = (),
                 nonneg: bool = True):
        self.option = option
        self.forms = {k: tuple(v) for k, v in forms.items()}
        self.help = help
        self.path_kinds = tuple(path_kinds)
        self.nonneg = nonneg

    def parse(self, text: str) -> tuple[str, tuple]:
        """``"pc:2:3"`` -> ``("pc", (2.0, 3.0))``; a path kind gives ``(kind, (path,))``.

        Every argument must be a finite number (>= 0 unless ``nonneg`` is False); the count must
        match the kind's form (its required names, plus at most its optional ones: only the
        numbers given are returned). Anything else raises ``OptionError(option, text, help)``.
        """
        s = str(text)
        kind, _, rest = s.partition(":")
        if kind in self.path_kinds:
            if not rest:
                raise OptionError(self.option, text, self.help)
            return kind, (rest,)
        names = self.forms.get(kind)
        if names is None:
            raise OptionError(self.option, text, self.help)
        parts = rest.split(":") if rest else []
        required = sum(1 for n in names if not n.startswith("["))
        if not required <= len(parts) <= len(names) or (not names and ":" in s):
            raise OptionError(self.option, text, self.help)
        try:
            vals = tuple(float(p) for p in parts)
        except ValueError:
            raise OptionError(self.option, text, self.help) from None
        if not all(math.isfinite(v) and (v >= 0 or not self.nonneg) for v in vals):
            raise OptionError(self.option, text, self.help)
        return kind, vals


def parse_spec(option: str, text: str, forms: Mapping[str, Sequence[str]], help: str,
               path_kinds: Sequence[str] = ()) -> tuple[str, tuple]:
    """Parse one ``kind:A:B`` string against ``forms`` (see :class:`Spec`)."""
    return Spec(option, forms, help, path_kinds).parse(text)
