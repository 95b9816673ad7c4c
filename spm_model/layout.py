"""Index layout of the flat float64 model vector read by every numba kernel, and of the kernels' work areas.

``PlatformParams.model_vector()`` packs the parameter set; the kernels read it by these
constant offsets (numba folds module-level integers into the compiled code).
``work_offsets`` lays out every flat work area of the project's kernels the same way.
"""

BASE = 0  # 18: base joint centres in {B}, (6, 3) row-major, m
PLAT = 18  # 18: platform joint centres in {P}, (6, 3) row-major, m
M_P = 36  # upper body (plate + payload) mass, kg
C_P = 37  # 3: its centre of mass in {P}, m
I_P = 40  # 9: its inertia about the centre of mass in {P}, kg m^2
M_1 = 49  # cylinder mass, kg
E_1 = 50  # cylinder centre of mass distance from the base joint along the leg, m
I_1 = 51  # cylinder transverse inertia about its centre of mass, kg m^2
M_2 = 52  # piston mass, kg
E_2 = 53  # piston centre of mass distance from the platform joint along the leg, m
I_2 = 54  # piston transverse inertia about its centre of mass, kg m^2
M_A = 55  # reflected rotor + screw inertia at the nut, kg
B_V = 56  # viscous friction, N s/m
F_C = 57  # Coulomb friction (plant truth; the controller's M, V, G never use it), N
V_C = 58  # Coulomb smoothing velocity (tanh width), m/s
K_ES = 59  # end-stop bumper stiffness beyond the stroke, N/m
C_ES = 60  # end-stop bumper damping, N s/m
GRAV = 61  # gravitational acceleration magnitude, m/s^2 (acts along -z of {B})
L_MIN = 62  # stroke minimum leg length, m
L_MAX = 63  # stroke maximum leg length, m
HOME = 64  # 6: home pose [x, y, z, alpha, beta, gamma], m and rad
SIZE = 70


def work_offsets(*fields: tuple[str, int]) -> tuple[dict[str, int], int]:
    """Offsets of named consecutive blocks in one flat float64 work area, and its total size.

    ``work_offsets(("R", 9), ("arms", 18))`` gives ``({"R": 0, "arms": 9}, 27)``. Every kernel
    work area in the project is laid out by this one function, never numbered by hand; the
    kernels read the offsets as module-level integers, which numba folds into the compiled code.
    """
    out: dict[str, int] = {}
    o = 0
    for name, n in fields:
        if name in out or n <= 0:
            raise ValueError(f"work area block {name!r}: names must be unique and sizes > 0")
        out[name] = o
        o += n
    return out, o
