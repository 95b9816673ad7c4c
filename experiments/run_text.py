"""How a run ended, in words: the phrases the console summary and the run report share.

Light to import (no numpy): ``spm simulate``'s human summary and ``spm report`` both say a
supervisor stop the same way from the same summary keys (``supervisor``,
``supervisor_stop_s``, ``supervisor_stop_after_stall``).
"""

from __future__ import annotations

# what the supervisor's breach value is, by reason (servo_loop.supervisor): (name, unit suffix)
BREACH_VALUE = {"leg soft limit": ("length", " m"), "leg speed": ("rate", " m/s"), "tracking error": ("error", " m"),
                "encoder jump": ("step", " m")}


def breach_text(sup: dict) -> str:
    """``leg soft limit (leg 4, length 0.800124 m)``: the supervisor's reason with the breaching leg and value.

    Parameters
    ----------
    sup : dict
        The summary's ``supervisor`` entry (``reason``, ``leg``, ``value``).

    Returns
    -------
    str
        The reason, with the leg and its value (in SI units) when the supervisor names a leg.
    """
    what = str(sup.get("reason"))
    if sup.get("leg") is not None and sup.get("value") is not None:
        name, unit = BREACH_VALUE.get(what, ("value", ""))
        what += f" (leg {sup['leg']}, {name} {sup['value']:.6g}{unit})"
    return what


def stall_text(st: dict) -> str:
    """``N ms after a M ms stall of this machine``, for a ``supervisor_stop_after_stall`` entry."""
    return f"{st['stop_after_ms']:.0f} ms after a {st['ms']:.0f} ms stall of this machine"


def stall_detail(st: dict) -> str:
    """The whole stall sentence of a stop: when the stall ended, the burst's total and why it explains the stop."""
    from .metrics import STOP_AFTER_STALL_S

    burst = (f"; {st['stalled_ms']:.0f} ms of stalls in the {1e3 * STOP_AFTER_STALL_S:.0f} ms before the stop"
             if st["stalls"] > 1 else "")
    return f"{stall_text(st)} (it ended at t = {st['t_s']:.3f} s{burst}): {st['why']}"


def snap_text(snap: dict) -> str:
    """``snapshot seq N of server X, A ms old (status)``, for a supervisor stop's ``snapshot`` entry."""
    if snap.get("seq") is None or snap.get("status") in ("none", "fallback"):
        return f"{snap.get('status', 'none')} dynamics (no server snapshot)"
    return (f"snapshot seq {snap['seq']} of server {snap.get('server_id') or '?'}, {snap['age_ms']:.2f} ms old "
            f"({snap['status']})")
