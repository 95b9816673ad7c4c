"""Receiver-side acceptance filter for dynamics snapshots: decode, then accept only current, new, plausible ones.

The servo passes every received payload to ``SnapshotGate.offer``; it returns the snapshot to
use or ``None``, never raises, and counts every outcome, so that
``accepted + sum(counts.values()) == offered`` always holds. Nothing is allocated per
payload: it is decoded into one of two preallocated snapshots (``decode_snapshot_into``), the
scratch one; an accepted snapshot becomes the current one and the other the next scratch.

Sequence numbers, so that no single message can lock the real server out: a snapshot must be
newer than the last accepted one, but not newer by more than the server's cycle allows in the
time since (``seq_jump``: ``SEQ_SLACK`` plus ``SEQ_PER_MS`` per ms, twenty times the fastest cycle
the server runs). Should a forged snapshot within that window still have raised the floor,
``RESYNC_AFTER`` consecutive snapshots below it that themselves increase (the real server's
stream) resynchronise the gate to them (counted as ``resynced``); and a server that leaves or
restarts (its liveliness, ``forget_sequence``) resets the window.
"""

from __future__ import annotations

from .codec import DECODE_REASONS, DecodeError, decode_snapshot_into, warm_up
from .messages import DynamicsSnapshot

#: Rejection reasons of the gate itself, after a successful decode (the plausibility checks last).
GATE_REASONS = ("foreign_run", "replayed", "seq_jump", "from_future", "fk_not_converged", "unknown_state",
                "pose_mismatch", "jacobian_mismatch", "twist_mismatch", "implausible_inertia", "implausible_gravity",
                "implausible_velocity")
#: Every key of ``SnapshotGate.counts``: the decode reasons, the gate's own, and ``"internal"``
#: (an unexpected exception inside the gate: a bug, counted rather than raised).
REJECTION_REASONS = tuple(sorted(DECODE_REASONS)) + GATE_REASONS + ("internal",)

#: Default tolerance (ns) on ``state_sample_time_ns`` being ahead of the receiver's clock. The
#: stamp is the servo's own encoder time echoed back, so it can only be "in the future" through
#: corruption, a foreign clock or a replay from another boot; 0.2 ms absorbs nothing but rounding.
DEFAULT_FUTURE_TOLERANCE_NS = 200_000
#: A snapshot may be this many ahead of the last accepted one at any time (a stalled or restarted
#: server, snapshots lost in transport) ...
SEQ_SLACK = 256
#: ... plus this many per ms since (the server runs at most one cycle per ms of servo states in
#: ``fast`` timing, one per 2-3 ms by default: 20 per ms leaves every genuine stream room).
SEQ_PER_MS = 20.0
#: This many consecutive "replayed" snapshots that increase among themselves: the floor was raised
#: by something that is not the server, which is this stream; the gate follows it again.
RESYNC_AFTER = 8


class SnapshotGate:
    """Accepts the snapshots of one run in increasing ``seq`` order, when they are plausible.

    Checks, in order, each rejection counted under its reason: decoding (the ``DecodeError``
    reason, e.g. ``"not_spd"``); ``run_id`` differs (``"foreign_run"``); ``seq`` not greater
    than the last accepted one (``"replayed"``, but see the resynchronisation in the module
    docstring) or too far beyond it (``"seq_jump"``); ``state_sample_time_ns > now_ns +
    future_tolerance_ns`` (``"from_future"``); ``fk_converged`` false (``"fk_not_converged"``);
    then, with a ``plausibility`` check, the physics (``protocol.plausibility``: the state it
    answers, the pose, J, the twist, M, G, V). Rejected snapshots leave the gate's state unchanged.

    Parameters
    ----------
    run_id : int
        The current run's uint64 identifier.
    future_tolerance_ns : int, optional
        Allowed lead of ``state_sample_time_ns`` over ``now_ns`` (ns), >= 0.
    plausibility : protocol.plausibility.PlausibilityCheck, optional
        The servo's physics checks against its own states and model; None: not checked.

    Attributes
    ----------
    counts : dict[str, int]
        Rejections by reason; every key of ``REJECTION_REASONS`` is present from the start.
    accepted : int
        Accepted snapshots.
    resynced : int
        Times the gate followed the server's stream again after a raised floor.
    last_seq : int or None
        ``seq`` of the last accepted snapshot.
    last_error : str or None
        Message of the last rejection, for logs.
    """

    __slots__ = ("run_id", "future_tolerance_ns", "counts", "accepted", "resynced", "last_seq", "last_error",
                 "plausibility", "_buffers", "_scratch", "_last_accept_ns", "_replay_run", "_replay_last")

    def __init__(self, run_id: int, future_tolerance_ns: int = DEFAULT_FUTURE_TOLERANCE_NS, plausibility=None):
        if isinstance(run_id, bool) or not isinstance(run_id, int) or not 0 <= run_id < 2**64:
            raise ValueError(f"run_id must be a uint64 int, got {run_id!r}")
        if isinstance(future_tolerance_ns, bool) or not isinstance(future_tolerance_ns, int) \
                or future_tolerance_ns < 0:
            raise ValueError(f"future_tolerance_ns must be an int >= 0, got {future_tolerance_ns!r}")
        self.run_id = run_id
        self.future_tolerance_ns = future_tolerance_ns
        self.counts = dict.fromkeys(REJECTION_REASONS, 0)
        self.accepted = 0
        self.resynced = 0
        self.last_seq: int | None = None
        self.last_error: str | None = None
        self.plausibility = plausibility
        self._buffers = (DynamicsSnapshot.empty(), DynamicsSnapshot.empty())
        self._scratch = 0  # index of the buffer the next payload is decoded into
        self._last_accept_ns = 0
        self._replay_run = 0  # consecutive "replayed" rejections that increased among themselves
        self._replay_last = -1
        warm_up()
        if plausibility is not None:
            plausibility.warm_up()

    def forget_sequence(self) -> None:
        """Forget the last accepted sequence number (the server left: a restarted one starts a new sequence)."""
        self.last_seq = None
        self._replay_run = 0

    @property
    def offered(self) -> int:
        """Payloads offered so far: ``accepted`` plus every rejection."""
        return self.accepted + sum(self.counts.values())

    @property
    def rejected(self) -> int:
        """Payloads rejected so far."""
        return sum(self.counts.values())

    def _reject(self, reason: str, message: str) -> None:
        self.counts[reason] += 1
        self.last_error = message

    def _sequence_rejection(self, seq: int, now_ns: int) -> str | None:
        """``"replayed"``, ``"seq_jump"`` or None (``seq`` may be taken, a resynchronisation included)."""
        last = self.last_seq
        if last is None:
            return None
        if seq <= last:
            if self._replay_run and seq > self._replay_last:
                self._replay_run += 1
            else:
                self._replay_run = 1
            self._replay_last = seq
            if self._replay_run < RESYNC_AFTER:
                return "replayed"
            return None  # the server's own stream under a raised floor: follow it (if it is plausible)
        allowed = SEQ_SLACK + SEQ_PER_MS * max(0, now_ns - self._last_accept_ns) * 1e-6
        if seq - last > allowed:
            return "seq_jump"
        return None

    def offer(self, data: bytes, now_ns: int) -> DynamicsSnapshot | None:
        """Decode and check one payload.

        Parameters
        ----------
        data : bytes
            The received payload (``sample.payload.to_bytes()``); anything else is rejected as
            ``"malformed"``.
        now_ns : int
            The receiver's ``CLOCK_MONOTONIC`` time (ns), e.g. ``time.monotonic_ns()``.

        Returns
        -------
        DynamicsSnapshot or None
            The snapshot if accepted, else ``None``. It is one of the gate's two buffers: valid
            until the next accepted offer, so a caller copies what it keeps.
        """
        try:
            snap = self._buffers[self._scratch]
            try:
                decode_snapshot_into(data, snap)
            except DecodeError as e:
                self._reject(e.reason, str(e))
                return None
            if snap.run_id != self.run_id:
                self._reject("foreign_run", f"run_id {snap.run_id:#x} is not this run's {self.run_id:#x}")
                return None
            resync = self.last_seq is not None and snap.seq <= self.last_seq
            why = self._sequence_rejection(snap.seq, now_ns)
            if why is not None:
                self._reject(why, f"seq {snap.seq} against last accepted {self.last_seq}")
                return None
            if snap.state_sample_time_ns > now_ns + self.future_tolerance_ns:
                self._reject("from_future", f"state_sample_time_ns {snap.state_sample_time_ns} is "
                                            f"{snap.state_sample_time_ns - now_ns} ns ahead of now")
                return None
            if not snap.fk_converged:
                self._reject("fk_not_converged", f"seq {snap.seq}: forward kinematics did not converge "
                                                 f"(residual {snap.fk_residual_m:.3g} m)")
                return None
            if self.plausibility is not None:
                why = self.plausibility.reason(snap)
                if why is not None:
                    self._reject(why, f"seq {snap.seq} (state {snap.state_seq}): {why}")
                    return None
            if resync:
                self.resynced += 1
            self.last_seq = snap.seq
            self._last_accept_ns = now_ns
            self._replay_run = 0
            self.accepted += 1
            self._scratch ^= 1  # this one is now the current snapshot; decode the next into the other
            return snap
        except Exception as e:  # noqa: BLE001 - the gate must never raise into the 1 ms loop
            self._reject("internal", f"{type(e).__name__}: {e}")
            return None
