"""One run's configuration and the pieces built from it, shared by ``spm simulate`` and the real servo.

``RunConfig`` is the typed, validated, frozen set of run options (controller, trajectory,
disturbance, duration, seed, payload error, ...). ``RunSetup`` turns it into the command
(sampled leg trajectory, stroke-checked), the controller configuration, the loop
configuration and the drive, so that the deterministic simulation and the real-time servo run
exactly the same pieces; only the clock and the dynamics link differ. The drive is made by a
factory named ``module:callable`` (default the simulated drive, ``hil.factory:make_drive``),
the seam a real drive plugs into.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from dataclasses import dataclass
from pathlib import Path

from spm_model import ParameterError, PlatformModel, default_params

from .controllers import KINDS, ControllerConfig
from .loop import LoopConfig
from .trajectory import is_analytic, sample_legs, trajectory_from_option

DEFAULT_DRIVE = "hil.factory:make_drive"


def csv_option(option: str, value, fn, *args):
    """``fn(*args)``, which reads the CSV file ``value`` names: one that is not UTF-8 text is a ParameterError."""
    try:
        return fn(*args)
    except UnicodeDecodeError as e:
        raise ParameterError(option, value, f"must be a UTF-8 text CSV file (byte {e.start}: {e.reason})") from None


def check_dir_option(option: str, value) -> None:
    """A directory option (created if missing): refuse a non-path, an existing file, or a path below a file."""
    if value is None or value == "":  # not given
        return
    if not isinstance(value, (str, Path)):
        raise ParameterError(option, value, "must be a directory path")
    p = Path(value)
    if p.exists() and not p.is_dir():
        raise ParameterError(option, str(value), "must be a directory, not an existing file")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ParameterError(option, str(value), f"must be a directory path ({str(parent)!r} is a file)")
            break


@dataclass(frozen=True)
class RunConfig:
    """Options shared by every way of running the servo; validated on construction."""

    controller: str = "enhanced"
    trajectory: str = "paper"
    disturbance: str = "forces"
    duration_s: float = 10.0
    seed: int = 0
    payload_error: float = 0.0
    amplifier_tau_s: float = 0.0
    out_dir: str | None = None
    plot_dir: str | None = None
    drive: str = DEFAULT_DRIVE
    compensation: str = "none"  # staleness compensation in the servo: none, velocity, pose

    def __post_init__(self):
        if self.controller not in KINDS:
            raise ParameterError("--controller", self.controller, f"must be one of {', '.join(KINDS)}")
        if not (isinstance(self.duration_s, (int, float)) and math.isfinite(self.duration_s)
                and 0 < self.duration_s <= 86400):
            raise ParameterError("--duration", self.duration_s, "must be a number of seconds in (0, 86400]")
        if isinstance(self.seed, bool) or not (isinstance(self.seed, int) and 0 <= self.seed < 2 ** 32):
            raise ParameterError("--seed", self.seed, "must be an integer in [0, 2^32)")
        if not (isinstance(self.payload_error, (int, float)) and math.isfinite(self.payload_error)
                and -0.5 <= self.payload_error <= 1.0):
            raise ParameterError("--payload-error", self.payload_error, "must be a fraction in [-0.5, 1.0]")
        if not (isinstance(self.amplifier_tau_s, (int, float)) and math.isfinite(self.amplifier_tau_s)
                and 0 <= self.amplifier_tau_s <= 0.1):
            raise ParameterError("--amplifier-tau", self.amplifier_tau_s, "must be between 0 and 0.1 s")
        from .compensation import MODES

        if self.compensation not in MODES:
            raise ParameterError("--compensation", self.compensation, f"must be one of {', '.join(MODES)}")
        if ":" not in str(self.drive):
            raise ParameterError("--drive", self.drive, "must be module:callable (e.g. hil.factory:make_drive)")
        check_dir_option("--out", self.out_dir)
        check_dir_option("--plot", self.plot_dir)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict):
        if not isinstance(d, dict):
            raise ParameterError("run", d, "must be an object of run options (RunConfig fields)")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ParameterError("config", sorted(unknown), f"unknown run options; allowed: {sorted(names)}")
        return cls(**d)


def resolve(spec: str, option: str = "--drive"):
    """``module:callable`` to the callable."""
    mod, _, name = str(spec).partition(":")
    try:
        return getattr(importlib.import_module(mod), name)
    except (ImportError, AttributeError) as e:
        raise ParameterError(option, spec, f"cannot be imported ({e})") from None


class RunSetup:
    """The pieces of a run, built (and so validated) before anything starts."""

    def __init__(self, cfg: RunConfig, model: PlatformModel | None = None, period_s: float = 1e-3):
        self.cfg = cfg
        self.model = model if model is not None else PlatformModel(default_params())
        traj = csv_option("--trajectory", cfg.trajectory, trajectory_from_option, cfg.trajectory, cfg.duration_s)
        self.trajectory = traj
        # a CSV trajectory sets its own length; the analytic ones run for --duration
        self.duration_s = cfg.duration_s if is_analytic(cfg.trajectory) else \
            min(cfg.duration_s, traj.duration_s)
        self.loop_cfg = LoopConfig(period_s=period_s, duration_s=self.duration_s)
        from .supervisor import SupervisorLimits

        self.supervisor_limits = SupervisorLimits()
        try:
            self.legs = sample_legs(traj, self.model, period_s, self.duration_s, self.supervisor_limits.soft_margin_m)
        except ParameterError as e:  # named by the trajectory's name: report the option's value
            if e.name != "--trajectory":
                raise
            raise ParameterError("--trajectory", cfg.trajectory, e.allowed) from None
        self.controller_cfg = ControllerConfig(kind=cfg.controller)
        self.make_drive = resolve(cfg.drive)
        # build one drive now: its factory validates the drive options before anything starts
        csv_option("--disturbance", cfg.disturbance, self.make_drive, self.model.params, cfg.disturbance,
                   cfg.payload_error, cfg.amplifier_tau_s)

    def supervisor(self, peak_force_n: float | None = None):
        """A fresh safety supervisor with the default limits (``servo_loop.supervisor``)."""
        from .supervisor import Supervisor

        g = self.model.params.geometry
        peak = self.model.params.actuator.peak_force_n if peak_force_n is None else peak_force_n
        return Supervisor(self.supervisor_limits, (g.stroke_min_m, g.stroke_max_m), peak, self.loop_cfg.period_s)

    def compensator(self):
        """The configured staleness compensation (``None`` for ``none``)."""
        if self.cfg.compensation == "none":
            return None
        from .compensation import Compensator

        return Compensator(self.cfg.compensation, self.model.vector, self.model.gravity)

    def drive(self):
        return self.make_drive(self.model.params, self.cfg.disturbance, self.cfg.payload_error,
                               self.cfg.amplifier_tau_s)
