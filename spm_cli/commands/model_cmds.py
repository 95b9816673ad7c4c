"""``spm workspace``, ``spm geometry``, ``spm model``: the platform model at a glance."""

from __future__ import annotations

from ..args import add_json, vector


class Workspace:
    name = "workspace"
    help = "single-DOF motion limits from the leg stroke, against the paper's Table 1"

    def add_arguments(self, p):
        add_json(p)

    def run(self, args):
        from spm_model import default_params
        from spm_model.workspace import TABLE_1, TOLERANCE, single_dof_limits

        from ..main import emit_json

        lim = single_dof_limits(default_params())
        if args.json:
            emit_json({
                "single_dof": {k: [v[0], v[1]] for k, v in lim.items()},
                "units": {"x": "m (offset from home)", "y": "m (offset from home)", "z": "m (absolute height)",
                          "alpha": "deg", "beta": "deg", "gamma": "deg"},
                "table_1": {k: list(v) for k, v in TABLE_1.items()},
                "within_tolerance": all(abs(lim[k][j] - TABLE_1[k][j]) <= TOLERANCE[k] for k in TABLE_1
                                        for j in range(2)),
            })
            return 0
        print(workspace_table(lim))
        return 0


def workspace_table(lim) -> str:
    from spm_model import POSE_NAMES
    from spm_model.workspace import TABLE_1

    rows = ["DOF     model min   model max   Table 1 min  Table 1 max   unit"]
    for k in POSE_NAMES:
        unit = "m" if k in "xyz" else "deg"
        f = "{:+10.4f}" if unit == "m" else "{:+10.2f}"
        rows.append(f"{k:6s}  {f.format(lim[k][0])}  {f.format(lim[k][1])}   {f.format(TABLE_1[k][0])}   "
                    f"{f.format(TABLE_1[k][1])}   {unit}")
    return "\n".join(rows)


class Geometry:
    name = "geometry"
    help = "the whole platform parameter set in SI units"

    def add_arguments(self, p):
        add_json(p)

    def run(self, args):
        from spm_model import default_params

        from ..main import emit_json

        d = default_params().to_dict()
        if args.json:
            emit_json(d)
            return 0
        import json

        print(json.dumps(d, indent=2))
        return 0


class Model:
    name = "model"
    help = "evaluate kinematics and dynamics at one state"

    def add_arguments(self, p):
        p.add_argument("--pose", default="0,0,0,0,0,0",
                       help="x,y,z,alpha,beta,gamma: offsets from home in m and degrees (default home)")
        p.add_argument("--twist", default="0,0,0,0,0,0",
                       help="vx,vy,vz,wx,wy,wz in m/s and rad/s, base frame (default at rest)")
        add_json(p)

    def run(self, args):
        import numpy as np

        from spm_model import POSE_NAMES, PlatformModel, offset_pose_to_absolute

        from ..main import emit_json

        offset = vector("--pose", args.pose, 6, "m and degrees")
        twist = vector("--twist", args.twist, 6, "m/s and rad/s")
        m = PlatformModel()
        pose = offset_pose_to_absolute(m.home, offset)
        ik = m.ik(pose)
        d = m.joint_dynamics(pose, twist)
        if d.rcond == 0.0:
            from spm_model import OptionError

            raise OptionError("--pose", args.pose, "is a singular configuration of the platform")
        ldot, _ = m.leg_rates(pose, twist)
        out = {
            "pose_offset": dict(zip(POSE_NAMES, offset.tolist())),
            "pose_absolute_m_rad": pose.tolist(),
            "legs_m": ik.lengths_m.tolist(),
            "leg_rates_mps": ldot.tolist(),
            "legs_outside_stroke": ik.violating_legs,
            "jacobian": d.J.tolist(),
            "M": d.M.tolist(),
            "V": d.V.tolist(),
            "G": d.G.tolist(),
            "static_forces_n": m.static_forces(pose).tolist(),
            "units": {"legs_m": "m", "M": "kg", "V": "N", "G": "N", "static_forces_n": "N",
                      "jacobian": "ldot = J @ [v, omega]"},
        }
        if args.json:
            emit_json(out)
            return 0
        np.set_printoptions(precision=4, suppress=True, linewidth=120)
        print(f"pose (absolute, m / rad): {pose}")
        print(f"legs (m): {ik.lengths_m}   outside stroke: {ik.violating_legs or 'none'}")
        print(f"J:\n{d.J}\nM (kg):\n{d.M}\nV (N): {d.V}\nG (N): {d.G}")
        print(f"static forces (N): {np.array(out['static_forces_n'])}")
        return 0


COMMANDS = [Workspace(), Geometry(), Model()]
