"""The dynamics link: the servo's side of the contract with the dynamics server, declared as ``Drive`` is.

The servo loop talks to the dynamics server only through a :class:`DynamicsLink`. Two
implementations: ``servo_loop.zenoh_link.ZenohLink`` (the real server in another process, over
zenoh) and ``dynamics_server.simulated_link.SimulatedLink`` (the server's own computation
under a timing model, in virtual time, for ``spm simulate``); :class:`NullLink` never delivers.

Contract, per call (``now_ns`` is the servo's clock, CLOCK_MONOTONIC or virtual):

============================  =====================================================================
``start(now_ns)``             once, before the first tick (the server may already be publishing)
``poll(now_ns, state)``       every tick, after the drive read; ``state`` is this tick's
                              ``ServoState`` (a simulated link computes from it). Returns the newest
                              *accepted* ``DynamicsSnapshot`` that arrived since the last poll, or
                              ``None``. The snapshot is the link's own buffer: valid until the next
                              ``poll``, so the servo copies what it keeps. Never blocks, never raises;
                              every rejected or superseded payload is counted.
``publish(state, now_ns)``    every tick, after the drive write: the state the server computes from.
                              Never blocks (a full transport drops), never raises: failures are counted.
``server_alive``              the server announced itself (liveliness) and has not left since.
``server_lost``               the server left since the last accepted snapshot: the servo falls back
                              at once instead of waiting for the snapshot's age to say so.
``counts``                    a fresh ``dict[str, int]`` of counters (accepted, rejected by reason, ...)
``close()``                   release the transport; safe to call twice.
============================  =====================================================================

Nothing here imports the servo or the server: this module is the contract between them.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from .messages import DynamicsSnapshot, ServoState

__all__ = ["DynamicsLink", "NullLink"]


class DynamicsLink(ABC):
    """The servo's view of the dynamics server (see the module docstring for the contract)."""

    name = "link"

    def start(self, now_ns: int) -> None:
        """Called once before the first tick; the default does nothing."""

    @abstractmethod
    def poll(self, now_ns: int, state: ServoState) -> DynamicsSnapshot | None:
        """The newest accepted snapshot since the last poll (the link's buffer, valid until the next poll), or None."""

    @abstractmethod
    def publish(self, state: ServoState, now_ns: int) -> None:
        """Send this tick's state to the server; never blocks, never raises."""

    @property
    def server_alive(self) -> bool:
        """Whether the server is known to be there (a link without liveliness says True)."""
        return True

    @property
    def server_lost(self) -> bool:
        """Whether the server left since the last accepted snapshot (the servo falls back at once)."""
        return False

    @property
    @abstractmethod
    def counts(self) -> dict:
        """The link's counters, as a new ``dict[str, int]``."""

    def close(self) -> None:
        """Release the transport; safe to call twice. The default does nothing."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class NullLink(DynamicsLink):
    """A link that never delivers: the servo keeps its initial dynamics (``--staleness frozen``)."""

    name = "null"

    def poll(self, now_ns: int, state: ServoState) -> None:
        return None

    def publish(self, state: ServoState, now_ns: int) -> None:
        pass

    @property
    def counts(self) -> dict:
        return {}  # nothing arrives, nothing is sent
