"""How far genuine snapshots stay from the servo's plausibility bounds: ``python -m experiments.plausibility_margins``.

Runs the deterministic simulation (the paper's run and the aggressive trajectory, by default),
captures every snapshot the simulated server delivers with the state it was computed from, and
measures, per check of ``protocol.plausibility``, the worst value genuine snapshots reach
beside its bound: the leg, Jacobian, leg-rate and gravity deviations against their tolerances,
the smallest and largest eigenvalue of ``M`` against ``[lam_lo, lam_hi]``, and ``|V_i|`` against
its bound. ``margin`` is the factor by which the worst genuine value stays inside (bound /
worst, or worst / bound for the lower eigenvalue bound). Every snapshot also goes through the
servo's own kernel (``rejected`` must be 0).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def _capture(trajectory: str, duration_s: float):
    """The snapshots a simulated run delivers, each with its state's legs and rates: a list of dicts."""
    from dynamics_server.simulated_link import SimulatedLink

    from .simulate import RunOptions, SimulationSetup

    setup = SimulationSetup(RunOptions(trajectory=trajectory, duration_s=duration_s, disturbance="forces"))
    loop, _ = setup.build()
    link = loop.link
    states: dict[int, tuple] = {}
    out = []
    poll = link.poll

    def recording_poll(now_ns, state):  # the servo's states and what the server answers to them
        states[state.seq] = (state.sample_time_ns, state.legs_m.copy(), state.leg_rates_mps.copy())
        snap = poll(now_ns, state)
        if snap is not None and snap.state_seq in states:
            t, legs, rates = states[snap.state_seq]
            out.append({"pose": snap.pose.copy(), "twist": snap.twist.copy(), "M": snap.M.copy(), "V": snap.V.copy(),
                        "G": snap.G.copy(), "J": snap.J.copy(), "legs": legs, "rates": rates})
        return snap

    assert isinstance(link, SimulatedLink)
    link.poll = recording_poll
    loop.run()
    return setup.model, out


def margins(trajectories=("paper", "aggressive"), duration_s: float = 10.0) -> dict:
    """Per trajectory: the worst genuine value of each check, its bound, the margin, and the kernel's rejections."""
    from protocol.plausibility import WORK_SIZE, PlausibilityBounds, check_terms
    from spm_model import dynamics as spm_dynamics
    from spm_model import kinematics as kin

    result = {}
    for traj in trajectories:
        model, snaps = _capture(traj, duration_s)
        b = PlausibilityBounds.from_model(model)
        vec = b.vector()
        kw = kin.KinematicsWork()
        work = np.zeros(WORK_SIZE)
        gx = np.zeros(6)
        worst = {"leg_m": 0.0, "jacobian": 0.0, "rate_mps": 0.0, "gravity_n": 0.0, "lam_min_kg": np.inf,
                 "lam_max_kg": 0.0, "v_over_bound": 0.0}
        rejected = 0
        for s in snaps:
            kin.leg_geometry(model.vector, s["pose"], kw.R, kw.arms, kw.units, kw.lengths)
            kin.leg_jacobian(kw.units, kw.arms, kw.J)
            worst["leg_m"] = max(worst["leg_m"], float(np.abs(kw.lengths - s["legs"]).max()))
            worst["jacobian"] = max(worst["jacobian"], float(np.abs(kw.J - s["J"]).max()))
            worst["rate_mps"] = max(worst["rate_mps"], float(np.abs(kw.J @ s["twist"] - s["rates"]).max()))
            spm_dynamics.gravity_wrench(model.vector, kw.R, kw.arms, kw.units, kw.lengths, model.gravity, np.zeros(6),
                                        gx)
            worst["gravity_n"] = max(worst["gravity_n"], float(np.abs(kw.J.T @ s["G"] - gx).max()))
            ev = np.linalg.eigvalsh(0.5 * (s["M"] + s["M"].T))
            worst["lam_min_kg"] = min(worst["lam_min_kg"], float(ev[0]))
            worst["lam_max_kg"] = max(worst["lam_max_kg"], float(ev[-1]))
            worst["v_over_bound"] = max(worst["v_over_bound"], float((np.abs(s["V"]) / np.array(b.v_max_n)).max()))
            if check_terms(model.vector, model.gravity, s["pose"], s["twist"], s["M"], s["V"], s["G"], s["J"],
                           s["legs"], s["rates"], vec, work):
                rejected += 1

        def ratio(bound, value):
            return float(bound / value) if value > 0 else None

        result[traj] = {
            "snapshots": len(snaps), "rejected": rejected, "worst": worst,
            "bounds": {"tol_leg_m": b.tol_leg_m, "tol_jacobian": b.tol_jacobian, "tol_rate_mps": b.tol_rate_mps,
                       "tol_gravity_n": b.tol_gravity_n, "lam_lo_kg": b.lam_lo_kg, "lam_hi_kg": b.lam_hi_kg,
                       "v_max_n": list(b.v_max_n), "workspace_samples": b.samples},
            "margin": {"leg": ratio(b.tol_leg_m, worst["leg_m"]), "jacobian": ratio(b.tol_jacobian, worst["jacobian"]),
                       "rate": ratio(b.tol_rate_mps, worst["rate_mps"]),
                       "gravity": ratio(b.tol_gravity_n, worst["gravity_n"]),
                       "lam_min": ratio(worst["lam_min_kg"], b.lam_lo_kg), "lam_max": ratio(b.lam_hi_kg,
                                                                                           worst["lam_max_kg"]),
                       "velocity": ratio(1.0, worst["v_over_bound"])},
        }
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.plausibility_margins", description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=10.0, help="seconds per run (default 10)")
    p.add_argument("--trajectory", action="append", default=None, help="paper, aggressive, ... (repeatable)")
    a = p.parse_args(argv)
    res = margins(tuple(a.trajectory or ("paper", "aggressive")), a.duration)
    sys.stdout.write(json.dumps(res, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
