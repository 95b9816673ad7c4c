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
    help = "the whole platform parameter set in SI units (a table; --json: the machine-readable set)"

    def add_arguments(self, p):
        add_json(p)

    def run(self, args):
        from spm_model import default_params

        from ..main import emit_json

        d = default_params().to_dict()
        if args.json:
            emit_json(d)
            return 0
        print(geometry_table(d))
        return 0


def _g(v) -> str:
    """A number for the geometry table: 7 significant digits, no float noise."""
    return format(float(v), ".7g") if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def _vec(v, spec: str = "+.4f") -> str:
    return "(" + ", ".join(format(float(x), spec) for x in v) + ")"


def geometry_table(d: dict) -> str:
    """``spm geometry`` for a reader: the parameter set of ``PlatformParams.to_dict()`` as labelled tables.

    Every key of ``d`` is shown: the joints per leg, the home pose, the stroke, the bodies (mass,
    centre of mass, inertia: its diagonal when the off-diagonal terms are zero), the actuator and
    anything else as ``key  value`` lines (keys carry their units: ``_m``, ``_kg``, ``_deg``, ...).

    Parameters
    ----------
    d : dict
        ``spm_model.default_params().to_dict()`` (SI units, angles in degrees).

    Returns
    -------
    str
        The table, lines of at most about 110 characters.
    """
    done = set()
    out = ["Platform parameters (SI units; angles in degrees). spm geometry --json gives the same set as JSON."]

    def section(title):
        out.extend(["", title])

    def kv(key, value, width=32):
        out.append(f"  {key:{width}s} {value}")

    if isinstance(d.get("frames"), dict):
        section("frames")
        for k, v in d["frames"].items():
            kv(k, v, 10)
        done.add("frames")
    if "euler_convention" in d:
        section("angles")
        kv("euler_convention", d["euler_convention"], 16)
        done.add("euler_convention")
    bj, pj = d.get("base_joints_m"), d.get("platform_joints_m")
    if isinstance(bj, list) and isinstance(pj, list) and len(bj) == len(pj):
        section("joint centres (m)   base x     base y     base z   platform x platform y platform z")
        for i, (b, q) in enumerate(zip(bj, pj), start=1):
            out.append(f"  leg {i}             " + " ".join(f"{float(x):+10.4f}" for x in (*b, *q)))
        done |= {"base_joints_m", "platform_joints_m"}
    if isinstance(d.get("home_pose"), dict):
        section("home_pose")
        out.append("  " + ", ".join(f"{k} {_g(v)}" for k, v in d["home_pose"].items()))
        done.add("home_pose")
    if "stroke_m" in d or "hard_stop_m" in d:
        section("leg length (m)")
        if "stroke_m" in d:
            kv("stroke_m (min, max)", _vec(d["stroke_m"], ".7g"))
        if "hard_stop_m" in d:
            kv("hard_stop_m (min, max)", _vec(d["hard_stop_m"], ".7g"))
        done |= {"stroke_m", "hard_stop_m"}
    if isinstance(d.get("geometry"), dict):
        section("geometry (fitted to the paper's Table 1)")
        for k, v in d["geometry"].items():
            kv(k, _g(v))
        done.add("geometry")
    if isinstance(d.get("bodies"), dict):
        section("bodies         mass_kg  com_m (x, y, z)              inertia_kgm2 about the com (diagonal)")
        notes = []
        for name, b in d["bodies"].items():
            inertia = b.get("inertia_kgm2") or [[0.0] * 3] * 3
            off = any(float(inertia[i][j]) != 0.0 for i in range(3) for j in range(3) if i != j)
            it = str(inertia) if off else _vec([inertia[i][i] for i in range(3)], ".6g")
            out.append(f"  {name:12s} {float(b.get('mass_kg', float('nan'))):8.3f}  {_vec(b.get('com_m', []), '+.4f'):28s} "
                       f"{it}")
            if b.get("frame"):
                notes.append(f"  {name}: {b['frame']}")
        out.extend(notes)
        done.add("bodies")
    if isinstance(d.get("actuator"), dict):
        section("actuator (each leg)")
        for k, v in d["actuator"].items():
            kv(k, _g(v))
        done.add("actuator")
    rest = {k: v for k, v in d.items() if k not in done}
    if rest:
        section("other")
        for k, v in rest.items():
            kv(k, _g(v) if not isinstance(v, (dict, list)) else v)
    return "\n".join(out)


_POSE_KEYS = ("x_m", "y_m", "z_m", "alpha_deg", "beta_deg", "gamma_deg")
_TWIST_KEYS = ("vx_mps", "vy_mps", "vz_mps", "wx_degps", "wy_degps", "wz_degps")


class Model:
    name = "model"
    help = "evaluate kinematics and dynamics at one state (angles in degrees, in and out)"

    def add_arguments(self, p):
        p.add_argument("--pose", default="0,0,0,0,0,0",
                       help="x,y,z,alpha,beta,gamma: offsets from home in m and degrees (default home)")
        p.add_argument("--twist", default="0,0,0,0,0,0",
                       help="vx,vy,vz,wx,wy,wz in m/s and degrees/s, base frame (default at rest)")
        add_json(p)

    def run(self, args):
        import numpy as np

        from spm_model import PlatformModel, offset_pose_to_absolute

        from ..main import emit_json

        offset = vector("--pose", args.pose, 6, "m and degrees")
        twist_in = vector("--twist", args.twist, 6, "m/s and degrees/s")
        twist = np.concatenate([twist_in[:3], np.radians(twist_in[3:])])  # the model's rad/s
        m = PlatformModel()
        pose = offset_pose_to_absolute(m.home, offset)
        ik = m.ik(pose)
        d = m.joint_dynamics(pose, twist)
        if d.rcond == 0.0:
            from spm_model import OptionError

            raise OptionError("--pose", args.pose, "is a singular configuration of the platform")
        ldot, _ = m.leg_rates(pose, twist)
        absolute = np.concatenate([pose[:3], np.degrees(pose[3:])])
        out = {
            "pose_offset": dict(zip(_POSE_KEYS, offset.tolist())),
            "pose_absolute": dict(zip(_POSE_KEYS, absolute.tolist())),
            "twist": dict(zip(_TWIST_KEYS, twist_in.tolist())),
            "legs_m": ik.lengths_m.tolist(),
            "leg_rates_mps": ldot.tolist(),
            "legs_outside_stroke": ik.violating_legs,
            "jacobian": d.J.tolist(),
            "M": d.M.tolist(),
            "V": d.V.tolist(),
            "G": d.G.tolist(),
            "static_forces_n": m.static_forces(pose).tolist(),
            "units": {"pose_offset": "m and deg, from home", "pose_absolute": "m and deg",
                      "twist": "m/s and deg/s, base frame", "legs_m": "m", "leg_rates_mps": "m/s", "M": "kg",
                      "V": "N", "G": "N", "static_forces_n": "N",
                      "jacobian": "ldot (m/s) = J @ [v (m/s), omega (rad/s)]: the last three columns are per rad/s"},
        }
        if args.json:
            emit_json(out)
            return 0
        np.set_printoptions(precision=4, suppress=True, linewidth=120)
        print("pose (absolute): " + ", ".join(f"{k} {v:.6g}" for k, v in out["pose_absolute"].items()))
        print(f"legs (m): {ik.lengths_m}   outside stroke: {ik.violating_legs or 'none'}")
        print(f"leg rates (m/s): {ldot}")
        print(f"J (leg rates per [v in m/s, omega in rad/s]):\n{d.J}\nM (kg):\n{d.M}\nV (N): {d.V}\nG (N): {d.G}")
        print(f"static forces (N): {np.array(out['static_forces_n'])}")
        return 0


COMMANDS = [Workspace(), Geometry(), Model()]
