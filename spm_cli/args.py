"""Parsing helpers shared by the subcommands; bad values raise ``OptionError`` (exit code 2)."""

from __future__ import annotations

import math

from spm_model import OptionError


def vector(option: str, text: str, n: int, unit: str):
    """``"a,b,c"`` to a float array of length ``n``, finite values only."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise OptionError(option, text, f"must be {n} comma-separated numbers ({unit})") from None
    if len(vals) != n:
        raise OptionError(option, text, f"must be {n} comma-separated numbers ({unit}), got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise OptionError(option, text, "must be finite numbers")
    import numpy as np

    return np.array(vals)


def add_json(parser) -> None:
    parser.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
