"""Which real-time runs the suite retries: stops this VM's stalls caused, and no others."""

from tests.support.processes import stall_spoiled


def _sj(reason=None, t_s=None, stalls=(), longest=None):
    return {"supervisor": None if reason is None else {"reason": reason, "t_s": t_s},
            "stalls": {"count": len(stalls), "longest_ms": longest if longest is not None else
                       max([ms for _, ms in stalls], default=0.0), "list": [list(s) for s in stalls]}}


def test_a_clean_run_is_not_spoiled():
    assert not stall_spoiled(_sj(stalls=[(1.0, 12.0)]))


def test_a_stall_beyond_the_limit_spoils_the_run():
    assert stall_spoiled(_sj(stalls=[(1.0, 130.0)]))


def test_a_saturation_stop_right_after_a_stall_is_the_stalls_doing():
    # the measured case: a 55 ms stall at the start, the saturation stop 54 ms later
    assert stall_spoiled(_sj("force saturation", 0.111, [(0.0575, 54.5)]))


def test_a_stop_far_from_any_stall_is_a_real_failure():
    assert not stall_spoiled(_sj("force saturation", 3.0, [(0.0575, 54.5)]))
    assert not stall_spoiled(_sj("tracking error", 2.0, [(1.9, 8.0)]))  # a stall too short to matter
    assert not stall_spoiled(_sj("leg speed", 1.0, [(1.2, 60.0)]))  # the stall came after the stop
    assert not stall_spoiled(_sj("leg speed", 1.0))  # no stall list at all


def test_a_stop_at_the_stalls_own_wake_up_is_the_stalls_doing_though_the_list_rounds_up():
    # servo.json lists stalls at the microsecond: a stop on the tick that ended the stall may read
    # up to half a microsecond earlier than it (measured: stop 4.3292829.., listed 4.329283)
    assert stall_spoiled(_sj("leg soft limit", 4.32928286, [(4.329283, 69.3)]))
    assert stall_spoiled(_sj("leg speed", 1.21867798, [(1.218678, 40.0)]))
    assert not stall_spoiled(_sj("leg speed", 1.2186, [(1.218678, 40.0)]))  # 78 us before it: not after it
