"""Controllers: kernels against numpy references, the paper's defining properties, signs."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from servo_loop.controllers import Controller, ControllerConfig, SmcGains, sat
from servo_loop.reference import SmcReference, pid_reference, velocity_reference
from servo_loop.velocity import VelocityEstimator
from spm_model import OptionError, ParameterError


def _spd(rng):
    a = rng.normal(size=(6, 6))
    return a @ a.T + 10 * np.eye(6)


@pytest.mark.parametrize("kind", ["conventional", "enhanced"])
@given(st.integers(0, 10_000))
def test_smc_kernel_matches_the_paper_equations(kind, seed):
    rng = np.random.default_rng(seed)
    c = Controller(ControllerConfig(kind=kind))
    g = SmcGains()
    ref = SmcReference(g.lambda_rad_s, g.s0_mps, g.k_n, g.omega_n_rad_s, g.h_rad_s, g.phi_rad_s, kind == "enhanced",
                       reentry_after_s=g.reentry_after_ms * 1e-3)
    t = 0.0
    for i in range(30):
        dt = 0.0 if i == 0 else 1e-3 * (1 + 0.3 * rng.uniform())
        if i in (12, 20):
            dt = rng.uniform(0.005, 0.2)  # a stall: shorter or longer than reentry_after_ms
        t += dt
        args = [rng.normal(0.85, 0.01, 6), rng.normal(0, 0.1, 6), rng.normal(0.85, 0.01, 6), rng.normal(0, 0.1, 6),
                rng.normal(0, 3, 6), _spd(rng), rng.normal(0, 5, 6), rng.normal(150, 10, 6)]
        u = c.update(t, dt, *args).copy()
        ur, sr, pr = ref.update(t, dt, *args)
        assert np.allclose(u, ur, rtol=1e-12, atol=1e-9)
        assert np.allclose(c.s, sr, atol=1e-12)
        assert np.allclose(c.phi_hat, pr, atol=1e-9)


def test_reaching_phase_alleviation_starts_on_the_surface():
    # eq. (5): g(0) = edot(0) + lambda e(0), so s(0) = 0 whatever the initial error
    c = Controller(ControllerConfig(kind="enhanced"))
    l = np.full(6, 0.85)
    M, V, G = np.eye(6) * 20, np.zeros(6), np.full(6, 140.0)
    c.update(0.0, 0.0, l, np.zeros(6), l + 0.003, np.full(6, 0.05), np.zeros(6), M, V, G)
    assert np.allclose(c.s, 0.0, atol=1e-15)
    # and g decays with phi: after 5/phi the alleviation term has (nearly) gone
    g0 = c.state[7]
    assert g0 == pytest.approx(-0.05 + 14 * math.pi * -0.003)


def test_a_stall_re_arms_the_alleviation_and_keeps_the_estimate():
    c = Controller(ControllerConfig(kind="enhanced"))
    l0 = np.full(6, 0.85)
    M, V, G = np.eye(6) * 20, np.zeros(6), np.full(6, 140.0)
    z = np.zeros(6)
    t = 0.0
    for i in range(50):
        t = i * 1e-3
        c.update(t, 0.0 if i == 0 else 1e-3, l0 + 0.0005 * np.sin(i / 7), z, l0, z, z, M, V, G)
    sigma = c.state[1:7].copy()
    assert np.abs(c.s).max() > 1e-3 and c.reentries == 0
    # 40 ms late: an ordinary stall, s is not touched
    c.update(t + 40e-3, 40e-3, l0 + 0.004, z, l0, z, z, M, V, G)
    assert c.reentries == 0 and np.abs(c.s).max() > 0.1
    # 60 ms late, 12 mm off and drifting: back on the surface at once, estimator integral kept
    t += 40e-3 + 60e-3
    sigma = c.state[1:7].copy()
    c.update(t, 60e-3, l0 + 0.012, np.full(6, 0.05), l0, z, z, M, V, G)
    assert c.reentries == 1
    assert np.allclose(c.s, 0.0, atol=1e-15)
    assert np.allclose(c.state[1:7], sigma)  # s = 0 added nothing; nothing reset
    # off: inf never re-arms
    off = Controller(ControllerConfig(kind="enhanced", smc=SmcGains(reentry_after_ms=math.inf)))
    off.update(0.0, 0.0, l0, z, l0, z, z, M, V, G)
    off.update(0.06, 0.06, l0 + 0.012, np.full(6, 0.05), l0, z, z, M, V, G)
    assert off.reentries == 0 and np.abs(off.s).max() > 0.5


@pytest.mark.parametrize("bad", [0.5, 1.0, -3, math.nan, "10"])
def test_bad_reentry_is_refused(bad):
    with pytest.raises(ParameterError, match="reentry_after_ms"):
        SmcGains(reentry_after_ms=bad)


def test_sat_is_the_boundary_layer_saturation():
    assert sat(0.5) == 0.5 and sat(3.0) == 1.0 and sat(-2.0) == -1.0 and sat(-1.0) == -1.0


def test_pid_kernel_matches_reference_with_antiwindup():
    rng = np.random.default_rng(3)
    cfg = ControllerConfig(kind="pid")
    c = Controller(cfg)
    p = cfg.pid
    e_int = np.zeros(6)
    for i in range(200):
        dt = 0.0 if i == 0 else 1e-3
        l, ld, l_d, ld_d = rng.normal(0.85, 0.01, 6), rng.normal(0, 0.1, 6), rng.normal(0.85, 0.01, 6), \
            rng.normal(0, 0.1, 6)
        G = rng.normal(150, 10, 6)
        u = c.update(i * 1e-3, dt, l, ld, l_d, ld_d, np.zeros(6), np.eye(6), np.zeros(6), G).copy()
        ur, e_int = pid_reference(e_int, l, ld, l_d, ld_d, G, p.kp_npm, p.ki_npms, p.kd_nspm, dt, p.integral_limit_n)
        assert np.allclose(u, ur, atol=1e-8)
    assert np.abs(c.state[13:19]).max() <= p.integral_limit_n / p.ki_npms + 1e-15


def test_pid_uses_gravity_feedforward_only_from_the_snapshot():
    c = Controller(ControllerConfig(kind="pid"))
    l = np.full(6, 0.85)
    G = np.arange(6.0) * 10 + 100
    u = c.update(0.0, 0.0, l, np.zeros(6), l, np.zeros(6), np.full(6, 5.0), np.eye(6) * 1e3, np.full(6, 50.0), G)
    assert np.allclose(u, G)  # no error: exactly the gravity feed-forward (M and V are not used)


def test_invalid_gains_and_kind_are_rejected():
    with pytest.raises(OptionError, match="--controller"):
        ControllerConfig(kind="lqr")
    with pytest.raises(ParameterError, match="smc.s0_mps"):
        SmcGains(s0_mps=0.0)
    with pytest.raises(ParameterError, match="smc.lambda_rad_s"):
        SmcGains(lambda_rad_s=float("nan"))


@given(st.integers(0, 1000), st.floats(50.0, 1000.0))
def test_velocity_filter_matches_reference(seed, fc):
    rng = np.random.default_rng(seed)
    counts = np.cumsum(rng.integers(-40, 40, size=(200, 6)), axis=0).astype(np.int64)
    est = VelocityEstimator(2.5e-3 / 12000 * 10, cutoff_hz=fc)
    out = np.zeros((200, 6))
    for i in range(200):
        out[i] = est.update(counts[i], 0.0 if i == 0 else 1e-3)
    ref = velocity_reference(counts, est.q, 1e-3, 1 / (2 * np.pi * fc))
    assert np.allclose(out, ref, atol=1e-12)


def test_velocity_estimate_of_a_quantised_ramp_converges_to_its_rate():
    q = 0.025 / 12000
    est = VelocityEstimator(q)
    v_true = 0.0371  # m/s: 17.8 counts per ms, not an integer
    for i in range(400):
        c = np.full(6, math.floor(0.85 / q + v_true * i * 1e-3 / q), dtype=np.int64)
        est.update(c, 0.0 if i == 0 else 1e-3)
    assert np.allclose(est.v, v_true, atol=q / 1e-3)  # within one count per tick
