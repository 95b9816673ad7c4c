"""An independent MuJoCo model of the 6-6 platform, for checking the project's closed-chain dynamics.

Used by ``tests/unit/test_mujoco_check.py``; described in ``docs/mujoco_check.md``.

What is built (``build_mjcf``)
------------------------------
* Per leg ``i``: a body ``cyl{i}`` fixed at the base joint ``B[i]`` with two hinges, ``ua{i}`` about
  the base ``x`` axis and then ``ub{i}`` about the (rotated) ``y`` axis: the U-joint. The leg axis is
  the body's ``z`` axis, ``u = Rx(a) Ry(b) e_z``. It carries the cylinder: mass ``m1`` at ``e1`` along
  ``z``, transverse inertia ``I1`` and a tiny axial inertia ``axial_inertia`` (MuJoCo needs > 0).
* Its child ``pis{i}`` on a slide ``sl{i}`` along ``z``: the slide coordinate *is* the leg length
  ``l`` (the body origin sits on the platform joint centre). Reflected rotor inertia ``m_a`` is the
  slide's ``armature``, viscous friction ``b_v`` its ``damping``; a motor (gear 1) drives it, so the
  actuator force ``u_i`` pushes the joints apart. Piston mass ``m2`` at ``-e2`` along ``z``, inertia
  ``I2`` transverse. A site ``tip{i}`` sits at the body origin.
* The upper body ``platform`` on a free joint; its body frame is the platform frame ``{P}`` (origin
  at the centroid), its inertia placed with ``inertial pos/fullinertia``; sites ``pj{i}`` at ``P[i]``.
* ``connect`` equalities ``tip{i}`` - ``pj{i}`` (the S-joints). MuJoCo enforces them softly; those
  are only used by ``soft_twist_rate`` to show how far off that is. The real check closes the loops
  exactly with a KKT system built from MuJoCo's open-tree quantities (``kkt_twist_rate``,
  ``kkt_inverse_dynamics``).

State mapping (``set_state``): from the project's pose ``X`` and twist ``nu = [v, omega]`` (base
frame): free joint ``qpos = [x, y, z, quat(R)]``, ``qvel = [v, R^T omega]`` (MuJoCo: linear part
in the world frame, angular part in the body frame); every leg's hinge angles from its unit vector,
slide = leg length, their rates from ``udot = (adot - ldot u) / l`` and ``ldot = u . adot`` with
``adot = v + omega x r`` the platform joint's velocity.
"""

from __future__ import annotations

import math

import numpy as np

import mujoco

AXIAL_INERTIA_KGM2 = 1e-9  # the axial moment MuJoCo must be given; the project's model takes it as 0
FD_STEP_S = 1e-5  # time step of the central difference for Jcdot qd


def _f(x) -> str:
    return " ".join(repr(float(v)) for v in np.atleast_1d(x))


def rotation_matrix(alpha: float, beta: float, gamma: float) -> np.ndarray:
    """``R = Rz(gamma) Ry(beta) Rx(alpha)``, the project's convention, written out here on purpose."""
    ca, sa, cb, sb, cg, sg = (math.cos(alpha), math.sin(alpha), math.cos(beta), math.sin(beta),
                              math.cos(gamma), math.sin(gamma))
    rx = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    ry = np.array([[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]])
    rz = np.array([[cg, -sg, 0.0], [sg, cg, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def build_mjcf(params, axial_inertia: float = AXIAL_INERTIA_KGM2) -> str:
    """The MJCF text of the platform described by ``params`` (a ``PlatformParams``)."""
    g = params.geometry
    B, P = g.base_joints_m(), g.platform_joints_m()
    ub = params.upper_body()
    I = ub.inertia
    cyl, pis, act = params.cylinder, params.piston, params.actuator
    legs = []
    for i in range(6):
        legs.append(f"""
    <body name="cyl{i}" pos="{_f(B[i])}">
      <joint name="ua{i}" type="hinge" axis="1 0 0" pos="0 0 0"/>
      <joint name="ub{i}" type="hinge" axis="0 1 0" pos="0 0 0"/>
      <inertial pos="0 0 {cyl.com_from_joint_m!r}" mass="{cyl.mass_kg!r}"
                diaginertia="{_f([cyl.transverse_inertia_kgm2, cyl.transverse_inertia_kgm2, axial_inertia])}"/>
      <body name="pis{i}" pos="0 0 0">
        <joint name="sl{i}" type="slide" axis="0 0 1" pos="0 0 0" ref="0"
               armature="{act.reflected_mass_kg!r}" damping="{act.viscous_friction_nspm!r}"/>
        <inertial pos="0 0 {-pis.com_from_joint_m!r}" mass="{pis.mass_kg!r}"
                  diaginertia="{_f([pis.transverse_inertia_kgm2, pis.transverse_inertia_kgm2, axial_inertia])}"/>
        <site name="tip{i}" pos="0 0 0"/>
      </body>
    </body>""")
    sites = "\n".join(f'      <site name="pj{i}" pos="{_f(P[i])}"/>' for i in range(6))
    eqs = "\n".join(f'    <connect name="s{i}" site1="tip{i}" site2="pj{i}"/>' for i in range(6))
    motors = "\n".join(f'    <motor name="m{i}" joint="sl{i}" gear="1"/>' for i in range(6))
    return f"""<mujoco model="spm_mujoco_check">
  <compiler angle="radian" autolimits="true" boundmass="0" boundinertia="0"/>
  <option gravity="0 0 {-params.gravity_mps2!r}" timestep="0.001"/>
  <worldbody>{''.join(legs)}
    <body name="platform" pos="0 0 {g.home_height_m!r}">
      <freejoint name="platform"/>
      <inertial pos="{_f(ub.com)}" mass="{ub.mass_kg!r}"
                fullinertia="{_f([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])}"/>
{sites}
    </body>
  </worldbody>
  <equality>
{eqs}
  </equality>
  <actuator>
{motors}
  </actuator>
</mujoco>
"""


class MujocoPlatform:
    """The MuJoCo model plus the state mapping and the exact (KKT) closed-loop dynamics."""

    def __init__(self, params, axial_inertia: float = AXIAL_INERTIA_KGM2, fd_step_s: float = FD_STEP_S):
        self.params = params
        self.xml = build_mjcf(params, axial_inertia)
        self.m = mujoco.MjModel.from_xml_string(self.xml)
        self.d = mujoco.MjData(self.m)
        self._d2 = mujoco.MjData(self.m)  # scratch for finite differences
        self.fd_step_s = fd_step_s
        m = self.m
        self.B = params.geometry.base_joints_m()
        self.P = params.geometry.platform_joints_m()
        self.nv = m.nv
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        self.hinge_a = [m.jnt_dofadr[jid(f"ua{i}")] for i in range(6)]
        self.hinge_b = [m.jnt_dofadr[jid(f"ub{i}")] for i in range(6)]
        self.slide = [m.jnt_dofadr[jid(f"sl{i}")] for i in range(6)]
        self.qa = [m.jnt_qposadr[jid(f"ua{i}")] for i in range(6)]
        self.qb = [m.jnt_qposadr[jid(f"ub{i}")] for i in range(6)]
        self.qs = [m.jnt_qposadr[jid(f"sl{i}")] for i in range(6)]
        self.free_q = m.jnt_qposadr[jid("platform")]
        self.free_v = m.jnt_dofadr[jid("platform")]
        self.body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "platform")
        sid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)
        self.tip = [sid(f"tip{i}") for i in range(6)]
        self.pj = [sid(f"pj{i}") for i in range(6)]
        self.leg_dofs = np.array([k for i in range(6) for k in (self.hinge_a[i], self.hinge_b[i], self.slide[i])])
        self.plat_dofs = np.arange(self.free_v, self.free_v + 6)
        # generalised force of each motor at unit control (gear 1 on the slide; read from MuJoCo)
        self.S = np.zeros((6, self.nv))
        for k in range(6):
            self.d.ctrl[:] = 0.0
            self.d.ctrl[k] = 1.0
            mujoco.mj_forward(m, self.d)
            self.S[k] = self.d.qfrc_actuator
        self.d.ctrl[:] = 0.0

    # ------------------------------------------------------------------ state
    def joint_state(self, pose, twist):
        """``(qpos, qvel)`` of the assembled mechanism at the project's ``pose`` and ``twist``."""
        pose = np.asarray(pose, float)
        twist = np.asarray(twist, float)
        R = rotation_matrix(*pose[3:6])
        v, w = twist[:3], twist[3:]
        qpos = np.zeros(self.m.nq)
        qvel = np.zeros(self.nv)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, R.ravel())
        qpos[self.free_q:self.free_q + 3] = pose[:3]
        qpos[self.free_q + 3:self.free_q + 7] = quat
        qvel[self.free_v:self.free_v + 3] = v
        qvel[self.free_v + 3:self.free_v + 6] = R.T @ w
        for i in range(6):
            r = R @ self.P[i]
            d = pose[:3] + r - self.B[i]
            l = float(np.linalg.norm(d))
            u = d / l
            adot = v + np.cross(w, r)
            ld = float(u @ adot)
            ud = (adot - ld * u) / l
            # u = Rx(a) Ry(b) e_z = [sin b, -sin a cos b, cos a cos b]
            b = math.atan2(u[0], math.hypot(u[1], u[2]))
            a = math.atan2(-u[1], u[2])
            bd = ud[0] / math.cos(b)
            ad = (u[1] * ud[2] - u[2] * ud[1]) / (u[1] ** 2 + u[2] ** 2)
            qpos[self.qa[i]], qpos[self.qb[i]], qpos[self.qs[i]] = a, b, l
            qvel[self.hinge_a[i]], qvel[self.hinge_b[i]], qvel[self.slide[i]] = ad, bd, ld
        return qpos, qvel

    def set_state(self, pose, twist, u=None, d=None):
        """Put the mechanism at ``(pose, twist)`` with motor forces ``u`` (N) and run ``mj_forward``."""
        d = self.d if d is None else d
        qpos, qvel = self.joint_state(pose, twist)
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        d.qacc_warmstart[:] = 0.0
        d.ctrl[:] = 0.0 if u is None else np.asarray(u, float)
        d.xfrc_applied[:] = 0.0
        d.qfrc_applied[:] = 0.0
        mujoco.mj_forward(self.m, d)
        return d

    # ------------------------------------------------------------------ constraint kinematics
    def _jc(self, d) -> np.ndarray:
        """Constraint Jacobian (18, nv): velocity of each piston tip minus its platform joint (needs kinematics)."""
        Jc = np.zeros((18, self.nv))
        a = np.zeros((3, self.nv))
        b = np.zeros((3, self.nv))
        for i in range(6):
            mujoco.mj_jacSite(self.m, d, a, None, self.tip[i])
            mujoco.mj_jacSite(self.m, d, b, None, self.pj[i])
            Jc[3 * i:3 * i + 3] = a - b
        return Jc

    def constraint_residual(self, d=None) -> float:
        """Largest distance between a piston tip and its platform joint, m."""
        d = self.d if d is None else d
        return max(float(np.linalg.norm(d.site_xpos[self.tip[i]] - d.site_xpos[self.pj[i]])) for i in range(6))

    def _jc_at(self, qpos) -> np.ndarray:
        d2 = self._d2
        d2.qpos[:] = qpos
        mujoco.mj_kinematics(self.m, d2)
        mujoco.mj_comPos(self.m, d2)
        return self._jc(d2)

    def jcdot_qd(self, d=None, method: str = "fd") -> np.ndarray:
        """``Jcdot qd`` (18,): central difference of ``Jc`` along ``qd`` ("fd"), or MuJoCo's ``mj_jacDot`` ("jacdot")."""
        d = self.d if d is None else d
        qd = d.qvel.copy()
        if method == "fd":
            h = self.fd_step_s
            qp, qm = d.qpos.copy(), d.qpos.copy()
            mujoco.mj_integratePos(self.m, qp, qd, h)
            mujoco.mj_integratePos(self.m, qm, qd, -h)
            return (self._jc_at(qp) - self._jc_at(qm)) @ qd / (2.0 * h)
        if method == "jacdot":  # needs d after mj_forward (cvel)
            out = np.zeros(18)
            a = np.zeros((3, self.nv))
            for i in range(6):
                mujoco.mj_jacDot(self.m, d, a, None, d.site_xpos[self.tip[i]], self.m.site_bodyid[self.tip[i]])
                t = a @ qd
                mujoco.mj_jacDot(self.m, d, a, None, d.site_xpos[self.pj[i]], self.m.site_bodyid[self.pj[i]])
                out[3 * i:3 * i + 3] = t - a @ qd
            return out
        raise ValueError(method)

    # ------------------------------------------------------------------ open-tree quantities
    def _wrench_qfrc(self, d, wrench) -> np.ndarray:
        """Generalised force of a wrench (force N, moment N m, base frame) applied at the centroid."""
        q = np.zeros(self.nv)
        if wrench is not None:
            w = np.asarray(wrench, float)
            mujoco.mj_applyFT(self.m, d, w[:3].copy(), w[3:].copy(), d.xpos[self.body].copy(), self.body, q)
        return q

    def open_tree(self, d=None):
        """``(M, f)`` with ``M`` the open-tree mass matrix (armature included) and ``f = passive - bias`` (nv,)."""
        d = self.d if d is None else d
        M = np.zeros((self.nv, self.nv))
        if hasattr(d, "qM"):  # MuJoCo 3.x: mj_fullM(m, dst, qM)
            mujoco.mj_fullM(self.m, M, d.qM)
        else:  # MuJoCo 4.x: mj_fullM(m, d, dst)
            mujoco.mj_fullM(self.m, d, M)
        return M, d.qfrc_passive - d.qfrc_bias

    def to_twist_rate(self, qacc, d=None) -> np.ndarray:
        """The project's ``[vdot, omegadot]`` (base frame) from MuJoCo's ``qacc``."""
        d = self.d if d is None else d
        R = d.xmat[self.body].reshape(3, 3)
        a = qacc[self.free_v:self.free_v + 6]
        return np.concatenate([a[:3], R @ a[3:]])

    def from_twist_rate(self, twist_rate, d=None) -> np.ndarray:
        """Free-joint ``qacc`` (6,) from the project's twist rate."""
        d = self.d if d is None else d
        R = d.xmat[self.body].reshape(3, 3)
        t = np.asarray(twist_rate, float)
        return np.concatenate([t[:3], R.T @ t[3:]])

    # ------------------------------------------------------------------ dynamics
    def kkt_twist_rate(self, pose, twist, u, wrench=None, jcdot: str = "fd", return_all: bool = False):
        """Forward dynamics with the loops closed exactly: the project's twist rate (6,).

        Solves ``[M Jc^T; Jc 0] [qdd; -lam] = [S^T u + passive - bias + J_w^T w; -Jcdot qd]``.
        """
        d = self.set_state(pose, twist, u)
        M, f = self.open_tree(d)
        rhs_q = d.qfrc_actuator + f + self._wrench_qfrc(d, wrench)
        Jc = self._jc(d)
        gam = self.jcdot_qd(d, jcdot)
        n, k = self.nv, Jc.shape[0]
        K = np.zeros((n + k, n + k))
        K[:n, :n] = M
        K[:n, n:] = Jc.T
        K[n:, :n] = Jc
        sol = np.linalg.solve(K, np.concatenate([rhs_q, -gam]))
        qacc = sol[:n]
        tr = self.to_twist_rate(qacc, d)
        if return_all:
            return tr, qacc, -sol[n:]
        return tr

    def kkt_inverse_dynamics(self, pose, twist, twist_rate, wrench=None, jcdot: str = "fd") -> np.ndarray:
        """Actuator forces u (N, (6,)) for the given twist rate, loops closed exactly.

        The leg accelerations follow from ``Jc qdd = -Jcdot qd`` with the platform's part given; then
        ``S^T u + Jc^T lam = M qdd - (passive - bias) - J_w^T w`` is square (nv equations, 6 + 18 unknowns).
        """
        d = self.set_state(pose, twist)
        M, f = self.open_tree(d)
        Jc = self._jc(d)
        gam = self.jcdot_qd(d, jcdot)
        qdd = np.zeros(self.nv)
        qdd[self.plat_dofs] = self.from_twist_rate(twist_rate, d)
        qdd[self.leg_dofs] = np.linalg.solve(Jc[:, self.leg_dofs], -gam - Jc[:, self.plat_dofs] @ qdd[self.plat_dofs])
        rhs = M @ qdd - f - self._wrench_qfrc(d, wrench)
        A = np.hstack([self.S.T, Jc.T])
        sol = np.linalg.solve(A, rhs)
        return sol[:6]

    def task_space_terms(self, pose):
        """``(H, N)``: the platform's task-space inertia ``N^T M N`` (6, 6) from MuJoCo, with ``qd = N nu``.

        Comparable to the project's ``Mx + m_a J^T J``.
        """
        N = np.zeros((self.nv, 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = 1.0
            N[:, k] = self.joint_state(pose, e)[1]
        d = self.set_state(pose, np.zeros(6))
        M, _ = self.open_tree(d)
        return N.T @ M @ N, N

    def leg_spin(self, d=None) -> np.ndarray:
        """Angular velocity of each leg about its own axis (rad/s, (6,)): the spin the U-joint gives it."""
        d = self.d if d is None else d
        out = np.zeros(6)
        jr = np.zeros((3, self.nv))
        for i in range(6):
            bid = self.m.site_bodyid[self.tip[i]]
            mujoco.mj_jacBody(self.m, d, None, jr, bid)
            w = jr @ d.qvel
            u = d.xmat[bid].reshape(3, 3)[:, 2]
            out[i] = float(u @ w)
        return out

    def soft_twist_rate(self, pose, twist, u, wrench=None) -> np.ndarray:
        """MuJoCo's own answer: ``mj_forward`` with the soft ``connect`` equalities (default solver settings)."""
        d = self.set_state(pose, twist, u)
        d.qfrc_applied[:] = self._wrench_qfrc(d, wrench)
        mujoco.mj_forward(self.m, d)
        return self.to_twist_rate(d.qacc, d)

    def apparent_slide_inertia(self, pose, soft: bool = True) -> np.ndarray:
        """Joint-space inertia (6, 6, kg) as the slides see it: ``(d lddot / d u)^-1`` at rest at ``pose``.

        ``soft``: from MuJoCo's own ``mj_forward`` (soft constraints); else from the KKT solution.
        Compare with the project's ``joint_dynamics(pose).M``.
        """
        def lddot(u):
            if soft:
                d = self.set_state(pose, np.zeros(6), u)
                return d.qacc[self.slide].copy()
            return self.kkt_twist_rate(pose, np.zeros(6), u, return_all=True)[1][self.slide]

        du = 100.0  # the map is affine in u: any step is exact up to rounding
        base = lddot(np.zeros(6))
        A = np.column_stack([(lddot(du * np.eye(6)[k]) - base) / du for k in range(6)])
        M = np.linalg.inv(A)
        return 0.5 * (M + M.T)


def relative_error(a, b) -> float:
    """``|a - b| / |b|`` (b is the reference)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


# ---------------------------------------------------------------------------- shared test cases

POSE_SPAN = np.array([0.07, 0.07, 0.035, math.radians(6), math.radians(6), math.radians(12)])


def check_params(params=None):
    """The parameter set of the check: the given (default) one with Coulomb friction off."""
    import dataclasses

    from spm_model import default_params

    p = default_params() if params is None else params
    return dataclasses.replace(p, actuator=dataclasses.replace(p.actuator, coulomb_friction_n=0.0))


def general_params():
    """A deliberately asymmetric platform: off-centre payload with a full inertia, other legs, more friction."""
    import dataclasses

    from spm_model import default_params
    from spm_model.params import LegBody, RigidBody

    p = default_params()
    Rq = rotation_matrix(0.3, -0.5, 0.9)
    ipl = Rq @ np.diag([1.2, 0.9, 1.6]) @ Rq.T
    return check_params(dataclasses.replace(
        p,
        payload=RigidBody(40.0, (0.06, -0.04, 0.08), tuple(map(tuple, ipl)), name="payload"),
        cylinder=LegBody(5.0, 0.31, 0.12, name="cylinder"),
        piston=LegBody(1.8, 0.12, 0.03, name="piston"),
        actuator=dataclasses.replace(p.actuator, viscous_friction_nspm=150.0),
        gravity_mps2=9.6))


def check_states(model, n: int, seed: int):
    """``n`` seeded cases ``(pose, twist, u, wrench, twist_rate)`` inside the stroke, nonzero twists.

    Poses: home plus a uniform draw in +-POSE_SPAN, scaled back towards home until every leg is
    inside the stroke (as ``tests/conftest.py`` does). Twists up to 0.4 m/s and 1.5 rad/s per
    component; forces: the static forces plus +-100 N; wrench: +-50 N, +-20 N m; twist rates for
    the inverse direction: +-3 m/s^2, +-10 rad/s^2.
    """
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        f = rng.uniform(-1.0, 1.0, 6)
        for s in (1.0, 0.7, 0.5, 0.3, 0.1):
            pose = model.home + s * f * POSE_SPAN
            if not model.ik(pose).violations:
                break
        else:
            continue
        twist = np.r_[rng.uniform(-0.4, 0.4, 3), rng.uniform(-1.5, 1.5, 3)]
        u = model.static_forces(pose) + rng.uniform(-100.0, 100.0, 6)
        wrench = np.r_[rng.uniform(-50.0, 50.0, 3), rng.uniform(-20.0, 20.0, 3)]
        rate = np.r_[rng.uniform(-3.0, 3.0, 3), rng.uniform(-10.0, 10.0, 3)]
        out.append((pose, twist, u, wrench, rate))
    return out


def errors(model, mjp, cases, jcdot: str = "fd"):
    """Relative errors over ``cases``: dict of arrays 'fd', 'fd_lin', 'fd_ang', 'id' (MuJoCo KKT as reference)."""
    fd, fl, fa, idd = [], [], [], []
    for pose, twist, u, w, rate in cases:
        a_p = model.forward_dynamics(pose, twist, u, wrench=w)
        a_m = mjp.kkt_twist_rate(pose, twist, u, wrench=w, jcdot=jcdot)
        fd.append(relative_error(a_p, a_m))
        fl.append(relative_error(a_p[:3], a_m[:3]))
        fa.append(relative_error(a_p[3:], a_m[3:]))
        idd.append(relative_error(model.inverse_dynamics(pose, twist, rate, wrench=w),
                                  mjp.kkt_inverse_dynamics(pose, twist, rate, wrench=w, jcdot=jcdot)))
    return {"fd": np.array(fd), "fd_lin": np.array(fl), "fd_ang": np.array(fa), "id": np.array(idd)}


def report(n: int = 40, seed: int = 20240611) -> None:  # pragma: no cover - prints the figures of docs/mujoco_check.md
    """Print the figures quoted in ``docs/mujoco_check.md``."""
    import time

    from spm_model import PlatformModel

    p = check_params()
    model = PlatformModel(p)
    cases = check_states(model, n, seed)
    s = lambda a: f"max {a.max():.1e}  median {np.median(a):.1e}"
    print(f"mujoco {mujoco.__version__}; {n} states, seed {seed}")
    t0 = time.perf_counter()
    mjp = MujocoPlatform(p)
    e = errors(model, mjp, cases)
    dt = (time.perf_counter() - t0) / (2 * n)
    print(f"default params, axial {AXIAL_INERTIA_KGM2:g} kg m^2, FD step {FD_STEP_S:g} s  ({dt * 1e3:.2f} ms per solve)")
    for k in ("fd", "fd_lin", "fd_ang", "id"):
        print(f"  {k:7s} {s(e[k])}")
    e = errors(model, mjp, cases, jcdot="jacdot")
    print(f"  Jcdot from mj_jacDot instead:  FD {s(e['fd'])}   ID {s(e['id'])}")
    gp = general_params()
    gm = PlatformModel(gp)
    gc = check_states(gm, n, seed + 1)
    e = errors(gm, MujocoPlatform(gp), gc)
    print(f"asymmetric params: FD {s(e['fd'])}   ID {s(e['id'])}")
    print("axial inertia given to MuJoCo (both leg bodies):")
    for ax in (1e-3, 1e-5, 1e-7, 1e-9, 1e-12):
        e = errors(model, MujocoPlatform(p, axial_inertia=ax), cases)
        print(f"  {ax:7.0e} kg m^2:  FD {s(e['fd'])}   ID {s(e['id'])}")
    print("central-difference step for Jcdot qd:")
    for h in (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8):
        e = errors(model, MujocoPlatform(p, fd_step_s=h), cases)
        print(f"  h = {h:5.0e} s:  FD {s(e['fd'])}   ID {s(e['id'])}")
    spin = max(np.abs(mjp.leg_spin(mjp.set_state(c[0], c[1]))).max() for c in cases)
    print(f"largest U-joint spin rate of a leg over the states: {spin:.3f} rad/s")
    print("MuJoCo's soft connect constraints (plain mj_forward), error of the twist rate vs KKT:")
    for d0 in (None, 0.99, 0.999, 0.9999):
        soft = MujocoPlatform(p)
        if d0 is not None:
            soft.m.eq_solimp[:, 0] = d0
            soft.m.eq_solimp[:, 1] = d0
        lab = "default solimp " + _f(soft.m.eq_solimp[0, :3]) if d0 is None else f"solimp d0 = dmax = {d0}"
        err = np.array([relative_error(soft.soft_twist_rate(c[0], c[1], c[2], c[3]),
                                       mjp.kkt_twist_rate(c[0], c[1], c[2], c[3])) for c in cases])
        Ms = soft.apparent_slide_inertia(cases[0][0])
        print(f"  {lab:34s} {s(err)}   min {err.min():.1e};  largest eigenvalue of the slide-measured "
              f"joint inertia {np.linalg.eigvalsh(Ms).max():.1f} kg")
    M = model.joint_dynamics(cases[0][0]).M
    print(f"  (project's joint-space inertia at state 0: largest eigenvalue {np.linalg.eigvalsh(M).max():.1f} kg)")


if __name__ == "__main__":  # pragma: no cover
    report()
