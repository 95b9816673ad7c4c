"""The six-axis device's process data (``servo_loop.fieldbus.mapping``), its EDS and the CiA 402 codes: pure checks."""

from __future__ import annotations

import pytest

from servo_loop.drive import Cia402StateMachine, DriveCommand, DriveState, FaultCode
from servo_loop.fieldbus import cia402 as X
from servo_loop.fieldbus import eds as E
from servo_loop.fieldbus import mapping as M
from spm_model import OptionError, default_params

S, C = DriveState, DriveCommand


# ---------------------------------------------------------------------------------------------- the bus budget
def test_frame_bits_with_worst_case_stuffing():
    # SOF..CRC = 34 + 8n bits, floor((34 + 8n - 1) / 4) stuff bits, 13 bits of trailer and intermission
    assert [M.frame_bits(n) for n in (0, 1, 4, 6, 8)] == [55, 65, 95, 115, 135]
    for bad in (-1, 9, 2.0):
        with pytest.raises(ValueError):
            M.frame_bits(bad)


def test_one_rpdo_and_one_tpdo_per_axis_do_not_fit_1_mbit_at_1_khz():
    b = M.per_axis_layout()
    assert b.frames_per_cycle == 13
    assert 1250 <= b.bits_per_cycle <= 1350  # "about 1,300 bits a cycle"
    assert b.load > 1.0
    with pytest.raises(OptionError, match="bus load"):
        M.check_budget(b)


def test_six_nodes_do_not_fit_either():
    assert M.six_node_layout().load > M.MAX_BUS_LOAD


def test_the_packed_mapping_fits_below_80_percent():
    b = M.check_budget(M.layout_budget(1_000_000, 1e-3))
    assert b.frames_per_cycle == 6  # SYNC, 2 RPDOs of torques, 3 TPDOs of positions
    assert b.cyclic_bits == 55 + 2 * 115 + 3 * 135
    assert b.load == pytest.approx((690 + 2 * 65 * 1e-3 / 1e-2) / 1000)  # plus two heartbeats of 10 ms
    assert b.load < M.MAX_BUS_LOAD
    assert 1.0 < b.peak_cycle_load < 1.1  # the rare cycle with the controlwords (or statuswords) and both heartbeats
    d = b.as_dict()
    assert set(d) == {"bitrate_bps", "cycle_us", "frames_per_cycle", "bits_per_cycle", "bus_load", "peak_cycle_load"}


@pytest.mark.parametrize("bitrate, cycle_s, ok", [(1_000_000, 1e-3, True), (500_000, 1e-3, False),
                                                  (500_000, 2e-3, True), (250_000, 1e-3, False)])
def test_the_budget_is_refused_above_80_percent_in_one_line(bitrate, cycle_s, ok):
    b = M.layout_budget(bitrate, cycle_s)
    if ok:
        assert M.check_budget(b) is b
    else:
        with pytest.raises(OptionError) as e:
            M.check_budget(b)
        assert "\n" not in str(e.value) and "80%" in str(e.value)


# ---------------------------------------------------------------------------------------------- the layout
def test_every_axis_is_mapped_once_at_its_0x800_offset():
    for base in (M.TARGET_TORQUE, M.POSITION_ACTUAL, M.CONTROLWORD, M.STATUSWORD):
        seen = [M.where_is(M.axis_index(base, a)) for a in range(6)]
        assert len({(p.number, p.direction, off) for p, off in seen}) == 6
    assert M.axis_index(M.STATUSWORD, 5) == 0x8841
    for p in M.PACKED_LAYOUT:
        assert 0 < p.dlc <= 8
    assert {p.cob_id(2) for p in M.PACKED_LAYOUT} == {0x202, 0x302, 0x402, 0x502, 0x182, 0x282, 0x382, 0x482, 0x4C2}
    with pytest.raises(ValueError):
        M.axis_index(M.STATUSWORD, 6)


def test_scaling_per_mille_of_the_rated_force():
    rated = default_params().actuator.rated_force_n
    assert M.permille(720.0, rated) == 3000 and M.permille(-720.0, rated) == -3000
    assert M.permille(0.12, rated) == 1 and M.permille(0.11, rated) == 0  # 0.24 N per unit, rounded
    assert M.permille(1e9, rated) == 32767 and M.permille(-1e9, rated) == -32768
    assert M.force_from_permille(M.permille(144.3, rated), rated) == pytest.approx(144.3, abs=0.121)


def test_positions_extend_past_32_bits():
    acc = M.unwrap_int32(2**31 - 2, 2**31 - 5, 100)
    assert acc == 103
    assert M.unwrap_int32(-(2**31) + 1, 2**31 - 1, 0) == 2  # wrapped forward
    assert M.unwrap_int32(2**31 - 1, -(2**31) + 1, 0) == -2


# ---------------------------------------------------------------------------------------------- the EDS
def test_the_shipped_eds_is_the_rendered_one():
    assert E.EDS_PATH.read_text() == E.render_eds(), "run: python -m servo_loop.fieldbus.eds"


def test_canopen_parses_the_eds_with_every_axis_and_pdo():
    od = E.load_object_dictionary(2)
    assert od.device_information.nr_of_RXPDO == 4 and od.device_information.nr_of_TXPDO == 5
    assert 1_000_000 in od.device_information.allowed_baudrates
    for a in range(6):
        for base in (M.CONTROLWORD, M.STATUSWORD, M.MODES_OF_OPERATION, M.MODES_DISPLAY, M.TARGET_TORQUE,
                     M.RATED_TORQUE, M.MAX_TORQUE, M.POSITION_ACTUAL, M.ERROR_CODE, M.QUICK_STOP_OPTION,
                     M.QUICK_STOP_DECELERATION, M.ABORT_CONNECTION_OPTION):
            assert M.axis_index(base, a) in od, hex(M.axis_index(base, a))
    for i in (0x1005, 0x1006, 0x1016, 0x1017, 0x1018, M.SIM_CONTROL):
        assert i in od
    for p in M.PACKED_LAYOUT:
        assert od[p.comm_index][1].default == p.cob_id(2)
        assert od[p.comm_index][2].default == p.trans_type
        assert od[p.map_index][0].default == len(p.objects)
        for k, (i, s, bits) in enumerate(p.objects):
            assert od[p.map_index][k + 1].default == i << 16 | s << 8 | bits
    act = default_params().actuator
    assert od[M.RATED_TORQUE].default == 240_000 and od[M.MAX_TORQUE].default == 3000
    assert od[M.QUICK_STOP_DECELERATION].default == round(8.0 / act.metres_per_count)


# ---------------------------------------------------------------------------------------------- CiA 402 codes
def test_statuswords_decode_to_their_states():
    for st in DriveState:
        assert X.decode_statusword(X.statusword(st)) == st
    assert X.decode_statusword(0x0001) is None
    assert X.least_enabled([S.OPERATION_ENABLED] * 5 + [S.FAULT]) == S.FAULT
    assert X.least_enabled([S.OPERATION_ENABLED] * 5 + [S.SWITCHED_ON]) == S.SWITCHED_ON


def test_controlwords_follow_the_contract_table():
    # every allowed transition, driven by the controlword that commands it, reaches the contract's state
    from hil.conformance import EXPECTED_TRANSITIONS

    for (state, cmd), expected in EXPECTED_TRANSITIONS.items():
        got = X.command_from_controlword(X.controlword(cmd), 0x0000 if cmd != C.FAULT_RESET else 0, state)
        sm = Cia402StateMachine()
        sm.state = state
        assert not sm.apply(got) & 16, (state, cmd, got)
        assert sm.state == expected, (state.name, cmd.name, got)
    assert X.command_from_controlword(0x0080, 0x0000, S.FAULT) == C.FAULT_RESET  # the rising edge
    assert X.command_from_controlword(0x0080, 0x0080, S.FAULT) is None  # held high: nothing
    assert X.command_from_controlword(0x0007, 0x000F, S.OPERATION_ENABLED) == C.DISABLE_OPERATION


@pytest.mark.parametrize("code, fault", [(0x8611, FaultCode.FOLLOWING_ERROR), (0x8612, FaultCode.OVER_TRAVEL),
                                         (0x2310, FaultCode.OVER_CURRENT), (0x7305, FaultCode.ENCODER),
                                         (0x8130, FaultCode.COMMUNICATION), (0x8100, FaultCode.COMMUNICATION),
                                         (0x5530, FaultCode.INTERNAL), (0x0000, FaultCode.NONE)])
def test_error_codes_map_onto_fault_codes(code, fault):
    assert X.fault_from_code(code) == fault


def test_every_fault_the_node_can_raise_comes_back_as_itself():
    for f in FaultCode:
        back = X.fault_from_code(X.emcy_code(f))
        assert back == (FaultCode.FOLLOWING_ERROR if f == FaultCode.INJECTED else f)
    assert X.error_register(0x8611) & X.ERR_PROFILE and X.error_register(0x8130) & X.ERR_COMMUNICATION
    assert X.error_register(0) == 0
