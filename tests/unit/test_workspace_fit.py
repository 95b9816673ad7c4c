"""Table 1 reproduced by the default geometry; the committed fit is the fitting tool's optimum."""

import dataclasses
import json

import numpy as np
import pytest

from spm_model import HexapodGeometry, default_params
from spm_model import fit
from spm_model.workspace import TABLE_1, TOLERANCE, single_dof_limits


def test_default_geometry_reproduces_table_1_within_tolerance():
    lim = single_dof_limits(default_params())
    for k, (lo, hi) in TABLE_1.items():
        assert abs(lim[k][0] - lo) <= TOLERANCE[k], k
        assert abs(lim[k][1] - hi) <= TOLERANCE[k], k


def test_closed_form_limits_agree_with_bisection_on_the_ik_kernel(model):
    lim = single_dof_limits(default_params())
    for k, name in enumerate(("x", "y", "z", "alpha", "beta", "gamma")):
        for j, sign in enumerate((-1.0, 1.0)):
            def inside(q):
                p = model.home.copy()
                p[k] += q
                return model.ik(p).violations == 0
            lo, hi = 0.0, sign * (0.3 if k < 3 else 0.6)
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if inside(mid) else (lo, mid)
            expect = lim[name][j] - (model.home[2] if name == "z" else 0.0)
            got = lo if k < 3 else np.degrees(lo)
            assert got == pytest.approx(expect, abs=1e-9), name


def test_committed_fit_matches_defaults_and_is_an_optimum():
    res = json.loads(fit.RESULT_PATH.read_text())
    defaults = dataclasses.asdict(HexapodGeometry())
    x = np.array([res["parameters"][f] for f in fit.FIELDS])
    for f in fit.FIELDS:
        assert defaults[f] == pytest.approx(res["parameters"][f], abs=5e-6), f
    r0 = fit.residuals(x)
    assert res["max_deviation_over_tolerance"] == pytest.approx(np.abs(r0).max(), rel=1e-9)
    # a few more LM iterations from the committed result do not find a better fit
    x2, r2 = fit.levenberg_marquardt(x, iters=5, tol=0.0)
    assert r2 @ r2 >= r0 @ r0 * (1 - 1e-6)


def test_fit_recovers_the_optimum_from_a_perturbed_start():
    res = json.loads(fit.RESULT_PATH.read_text())
    x = np.array([res["parameters"][f] for f in fit.FIELDS])
    start = x * (1 + np.array([0.03, -0.03, 0.05, -0.05, 0.01, 0.0, 0.0]))
    x2, r2 = fit.levenberg_marquardt(start, iters=200)
    assert np.abs(r2).max() <= 0.55
    assert np.allclose(x2, x, rtol=2e-3)
