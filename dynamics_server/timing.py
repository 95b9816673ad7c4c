"""Timing of the dynamics server: its cycle, the injected delays, and the simulated link's staleness models.

Every option here is a ``kind:A:B`` string, parsed by the one spec parser
(``spm_model.argcheck.Spec``); times are in ms.

``--timing`` (the real server's cycle): ``pc:A:B`` (default ``pc:2:3``, the paper's PC: each
cycle takes between A and B ms, uniformly, from the newest servo state; the result is
delivered at the cycle's end and the next cycle begins), ``pc-normal:MEAN:SD`` (the same with a
normal cycle time, clipped at 0), ``period:P`` (a cycle every P ms on absolute deadlines) and
``fast`` (as fast as it can: one cycle per new servo state, no padding).

Delay models (``--publish-delay``, ``--extra-compute``): ``none``, ``const:D``, ``uniform:A:B``,
``normal:MEAN:SD`` (clipped at 0).

``--staleness`` (``spm simulate``'s timing model of the whole server, ``simulated_link``):

* ``none``: computed in the same tick from that tick's state (staleness 0);
* ``const:D``: one per tick, D ms late;
* ``uniform:A:B``: one per tick, each between A and B ms late (seeded; a snapshot overtaken by
  a newer one is dropped, as the servo's gate drops out-of-order sequence numbers);
* ``period:P:D``: one every P ms, D ms late (update period separate from latency);
* ``pc:A:B`` (default ``pc:2:3``): the paper's PC between two processes, as ``spm launch`` runs
  it; each cycle starts from the newest servo state that has reached the server, takes between
  A and B ms, and the next cycle begins; the snapshot reaches the servo after the transport.
  By default the servo state takes ``DEFAULT_UP_MS`` to the server and the snapshot
  ``DEFAULT_DOWN_MS`` to the servo (what ``spm bench`` measures here, see below);
  ``pc:A:B:UP:DOWN`` sets each (ms), ``pc:A:B:T`` both to T; ``pc:A:B:0`` is ``pc0:A:B``;
* ``pc0:A:B``: the same PC with no transport at all (the model ``pc:A:B`` was until issue 14:
  a run with it gives the very records it gave then);
* ``frozen``: M, V, G computed once at home, never updated (a reference, not a timing);
* ``trace:RUN_DIR``: the snapshot timing recorded by a real ``spm launch`` run, replayed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spm_model import OptionError
from spm_model.argcheck import Spec

_TIMING_HELP = "must be pc:A:B, pc-normal:MEAN:SD, period:P or fast (ms, 0 <= A <= B)"
_DELAY_HELP = "must be none, const:D, uniform:A:B or normal:MEAN:SD (ms, >= 0)"
_STALENESS_HELP = ("must be none, const:D, uniform:A:B, period:P:D, pc:A:B[:T or :UP:DOWN], pc0:A:B, frozen or "
                   "trace:RUN_DIR (ms, 0 <= A <= B, transport at most 10 ms)")
_TIMING_FORMS = {"fast": (), "period": ("P",), "pc": ("A", "B"), "pc-normal": ("MEAN", "SD")}
_DELAY_FORMS = {"none": (), "const": ("D",), "uniform": ("A", "B"), "normal": ("MEAN", "SD")}
_STALENESS_FORMS = {"none": (), "frozen": (), "const": ("D",), "uniform": ("A", "B"), "period": ("P", "D"),
                    "pc": ("A", "B", "[UP]", "[DOWN]"), "pc0": ("A", "B")}

#: The ``pc`` model's default transport (ms), from ``spm bench`` on this machine (2-core VM, quiet
#: hours of 16 December 2026): the servo state leaves at the end of its tick, ``servo_tick_us`` p50
#: ~0.1 ms after its sample, and crosses zenoh in ``zenoh_one_way_us`` p50 ~0.1 ms: 0.2 ms to the
#: server; the snapshot crosses zenoh only: 0.1 ms. docs/architecture.md compares the model with
#: ``spm launch``.
DEFAULT_UP_MS = 0.2
DEFAULT_DOWN_MS = 0.1
#: The largest transport the ``pc`` model takes (ms): the simulated link keeps this much history.
MAX_TRANSPORT_MS = 10.0


def _text(kind: str, a: float, b: float, nargs: int) -> str:
    return kind if nargs == 0 else (f"{kind}:{a:g}" if nargs == 1 else f"{kind}:{a:g}:{b:g}")


@dataclass(frozen=True)
class CycleTiming:
    """The real server's cycle (``--timing``)."""

    kind: str = "pc"
    a_ms: float = 2.0
    b_ms: float = 3.0

    @staticmethod
    def parse(text: str, option: str = "--timing") -> "CycleTiming":
        kind, v = Spec(option, _TIMING_FORMS, _TIMING_HELP).parse(text)
        if kind == "fast":
            return CycleTiming("fast", 0.0, 0.0)
        if kind == "period":
            if v[0] <= 0:
                raise OptionError(option, text, "period:P needs P > 0 ms")
            return CycleTiming("period", v[0], v[0])
        if kind == "pc" and (v[0] > v[1] or v[1] <= 0):
            raise OptionError(option, text, _TIMING_HELP)
        return CycleTiming(kind, v[0], v[1])

    def cycle_ns(self, rng: np.random.Generator) -> int:
        """Target duration of one cycle (ns); 0 for ``fast`` (no padding)."""
        if self.kind == "pc":
            return int(rng.uniform(self.a_ms, self.b_ms) * 1e6)
        if self.kind == "pc-normal":
            return int(max(0.0, rng.normal(self.a_ms, self.b_ms)) * 1e6)
        return 0

    def text(self) -> str:
        return _text(self.kind, self.a_ms, self.b_ms, len(_TIMING_FORMS[self.kind]))


@dataclass(frozen=True)
class DelayModel:
    """An injected delay (``--publish-delay``, ``--extra-compute``)."""

    kind: str = "none"
    a_ms: float = 0.0
    b_ms: float = 0.0

    @staticmethod
    def parse(text: str | None, option: str) -> "DelayModel":
        if text is None:
            return DelayModel()
        kind, v = Spec(option, _DELAY_FORMS, _DELAY_HELP).parse(text)
        if kind == "none":
            return DelayModel()
        if kind == "const":
            return DelayModel("const", v[0], v[0])
        if kind == "uniform" and v[0] > v[1]:
            raise OptionError(option, text, _DELAY_HELP)
        return DelayModel(kind, v[0], v[1])

    def sample_ns(self, rng: np.random.Generator) -> int:
        if self.kind == "none":
            return 0
        if self.kind == "const":
            return int(self.a_ms * 1e6)
        if self.kind == "uniform":
            return int(rng.uniform(self.a_ms, self.b_ms) * 1e6)
        return int(max(0.0, rng.normal(self.a_ms, self.b_ms)) * 1e6)

    def text(self) -> str:
        return "none" if self.kind == "none" else _text(self.kind, self.a_ms, self.b_ms, 1 if self.kind == "const"
                                                        else 2)


@dataclass(frozen=True)
class StalenessModel:
    """The simulated link's timing model (``--staleness``).

    ``a_ms``/``b_ms``: the kind's two times (ms); ``up_ms``/``down_ms``: the ``pc`` model's
    transport of the servo state to the server and of the snapshot to the servo (ms; 0 for
    every other kind, and for ``pc0``).
    """

    kind: str = "pc"
    a_ms: float = 2.0
    b_ms: float = 3.0
    trace_dir: str | None = None
    up_ms: float = DEFAULT_UP_MS
    down_ms: float = DEFAULT_DOWN_MS

    @staticmethod
    def parse(text: str) -> "StalenessModel":
        opt = "--staleness"
        kind, v = Spec(opt, _STALENESS_FORMS, _STALENESS_HELP, path_kinds=("trace",)).parse(text)
        if kind == "trace":
            d = v[0]
            if not (Path(d) / "record.json").exists():
                raise OptionError(opt, text, f"trace directory {d!r} holds no record.json of a spm launch run")
            return StalenessModel("trace", 0.0, 0.0, d, 0.0, 0.0)
        if kind == "const":
            return StalenessModel("const", v[0], v[0], None, 0.0, 0.0)
        if kind in ("uniform", "pc", "pc0"):
            if v[0] > v[1]:
                raise OptionError(opt, text, _STALENESS_HELP)
            if kind != "uniform" and v[1] <= 0:
                raise OptionError(opt, text, f"{kind}:A:B needs B > 0 ms (a cycle takes time)")
            if kind == "pc":
                up, down = (v[2], v[3]) if len(v) == 4 else ((v[2], v[2]) if len(v) == 3 else
                                                             (DEFAULT_UP_MS, DEFAULT_DOWN_MS))
                if max(up, down) > MAX_TRANSPORT_MS:
                    raise OptionError(opt, text, f"the pc model's transport must be at most {MAX_TRANSPORT_MS:g} ms")
                return StalenessModel("pc", v[0], v[1], None, up, down)
            return StalenessModel(kind, v[0], v[1], None, 0.0, 0.0)
        if kind == "period":
            if v[0] <= 0:
                raise OptionError(opt, text, "period:P:D needs P > 0 ms")
            return StalenessModel("period", v[0], v[1], None, 0.0, 0.0)
        return StalenessModel(kind, 0.0, 0.0, None, 0.0, 0.0)

    @property
    def transported(self) -> bool:
        """A ``pc`` model with some transport (``pc0`` and ``pc:A:B:0`` have none)."""
        return self.kind == "pc" and (self.up_ms > 0 or self.down_ms > 0)

    def text(self) -> str:
        if self.kind in ("none", "frozen"):
            return self.kind
        if self.kind == "trace":
            return f"trace:{self.trace_dir}"
        if self.kind == "const":
            return f"const:{self.a_ms:g}"
        base = f"{self.kind}:{self.a_ms:g}:{self.b_ms:g}"
        if self.kind == "pc" and (self.up_ms, self.down_ms) != (DEFAULT_UP_MS, DEFAULT_DOWN_MS):
            return f"{base}:{self.up_ms:g}" if self.up_ms == self.down_ms else f"{base}:{self.up_ms:g}:{self.down_ms:g}"
        return base
