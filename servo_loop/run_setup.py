"""One run's configuration and the pieces built from it, shared by ``spm simulate`` and the real servo.

``RunConfig`` is the typed, validated, frozen set of run options (controller, trajectory,
disturbance, duration, seed, payload error, drive, ...), each checked against the one limits
table (``servo_loop.options``). ``RunSetup`` turns it into the command (sampled leg trajectory,
stroke-checked), the controller, the loop options and the drive, so that the deterministic
simulation and the real-time servo run exactly the same pieces; only the clock and the
dynamics link differ. The drive is made by a factory, ``make(request: DriveRequest) -> Drive``,
named ``--drive NAME`` (:data:`DRIVES`) or ``--drive module:callable`` (a drive of your own,
``docs/writing_a_drive.md``), the seam a real drive plugs into.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from pathlib import Path

from spm_model import OptionError, PlatformModel, SetupError, ValidationError, default_params
from spm_model.argcheck import directory_path, one_of

from . import options as run_limits
from .compensation import MODES as COMPENSATION_MODES
from .controllers import KINDS, Controller, ControllerConfig
from .drive import Drive, DriveRequest
from .loop import LoopOptions, ServoLoop
from .supervisor import SupervisorLimits
from .trajectory import is_analytic, sample_legs, trajectory_from_option

from .options import DEFAULT_DRIVE, DRIVES  # noqa: E402,F401 (re-exported: the names --drive knows)


def csv_option(option: str, value, fn, *args):
    """``fn(*args)``, which reads the CSV file ``value`` names: one that is not UTF-8 text is an OptionError."""
    try:
        return fn(*args)
    except UnicodeDecodeError as e:
        raise OptionError(option, value, f"must be a UTF-8 text CSV file (byte {e.start}: {e.reason})") from None


def check_dir_option(option: str, value) -> None:
    """A directory option (created if missing): refuse a non-path, an existing file, or a path below a file."""
    directory_path(option, value)


def _drive_spec(spec) -> str:
    """``--drive``: a name of :data:`DRIVES` or ``module:callable``; returns the ``module:callable``."""
    if not isinstance(spec, str) or not spec:
        raise OptionError("--drive", spec, f"must be one of {', '.join(DRIVES)} or module:callable")
    if spec in DRIVES:
        return DRIVES[spec]
    mod, sep, name = spec.partition(":")
    if not sep or not mod or not name:
        raise OptionError("--drive", spec, f"must be one of {', '.join(DRIVES)} or module:callable "
                                           "(a drive factory, docs/writing_a_drive.md)")
    return spec


def resolve_factory(spec: str, option: str = "--drive"):
    """``--drive NAME|module:callable`` to the factory callable; a one-line OptionError when it cannot be."""
    target = _drive_spec(spec)
    mod, _, name = target.partition(":")
    try:
        obj = importlib.import_module(mod)
        for part in name.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as e:
        raise OptionError(option, spec, f"cannot be imported ({e})") from None
    if not callable(obj):
        raise OptionError(option, spec, "must name a callable: make(request: DriveRequest) -> Drive")
    return obj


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
    drive_options: dict = field(default_factory=dict)  # KEY=VALUE settings for the drive factory
    compensation: str = "none"  # staleness compensation in the servo: none, velocity, pose

    def __post_init__(self):
        one_of("--controller", self.controller, KINDS)
        object.__setattr__(self, "duration_s", run_limits.check("--duration", self.duration_s))
        run_limits.check("--seed", self.seed)
        object.__setattr__(self, "payload_error", run_limits.check("--payload-error", self.payload_error))
        object.__setattr__(self, "amplifier_tau_s", run_limits.check("--amplifier-tau", self.amplifier_tau_s))
        one_of("--compensation", self.compensation, COMPENSATION_MODES)
        _drive_spec(self.drive)
        if not isinstance(self.drive_options, dict) or not all(
                isinstance(k, str) and isinstance(v, str) for k, v in self.drive_options.items()):
            raise OptionError("--drive-option", self.drive_options, "must be KEY=VALUE settings (strings)")
        if not isinstance(self.trajectory, str):
            raise OptionError("--trajectory", self.trajectory, "must be paper, aggressive[:F] or a CSV file")
        if not isinstance(self.disturbance, str):
            raise OptionError("--disturbance", self.disturbance, "must be forces, base-motion, none or a CSV file")
        check_dir_option("--out", self.out_dir)
        check_dir_option("--plot", self.plot_dir)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict):
        if not isinstance(d, dict):
            raise OptionError("run", d, "must be an object of run options (RunConfig fields)")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise OptionError("config", sorted(unknown), f"unknown run options; allowed: {sorted(names)}")
        return cls(**d)


class RunSetup:
    """The pieces of a run, built (and so validated) before anything starts."""

    def __init__(self, cfg: RunConfig, model: PlatformModel | None = None, period_s: float = 1e-3):
        self.cfg = cfg
        self.model = model if model is not None else PlatformModel(default_params())
        self.period_s = period_s
        traj = csv_option("--trajectory", cfg.trajectory, trajectory_from_option, cfg.trajectory, cfg.duration_s)
        self.trajectory = traj
        if not is_analytic(cfg.trajectory) and traj.duration_s < cfg.duration_s:
            # a command that ends before the run does: refused, not silently cut (nor held at its last pose)
            raise OptionError("--trajectory", cfg.trajectory,
                              f"must last the whole run (--duration {cfg.duration_s:g} s) but "
                              f"lasts {traj.duration_s:g} s (its last time): give --duration {traj.duration_s:g} or "
                              "less, or a longer CSV")
        self.duration_s = cfg.duration_s  # the run's length (s): a CSV trajectory longer than it is run in part
        self.supervisor_limits = SupervisorLimits()
        try:
            self.legs = sample_legs(traj, self.model, period_s, self.duration_s, self.supervisor_limits.soft_margin_m)
        except ValidationError as e:  # named by the trajectory's name: report the option's value
            if e.name != "--trajectory":
                raise
            raise OptionError("--trajectory", cfg.trajectory, e.allowed) from None
        self.controller_cfg = ControllerConfig(kind=cfg.controller)
        self.make_drive = resolve_factory(cfg.drive)
        # build one drive now: its factory validates the drive options before anything starts
        self.drive()

    def loop_options(self, **changes) -> LoopOptions:
        """The loop's options for this run (``changes``: LoopOptions fields the caller sets, e.g. the run id)."""
        base = dict(model=self.model, period_s=self.period_s, duration_s=self.duration_s,
                    supervisor=self.supervisor_limits, compensation=self.cfg.compensation)
        return LoopOptions(**{**base, **changes})

    def controller(self) -> Controller:
        return Controller(self.controller_cfg)

    def drive_request(self, realtime: bool = True, run_dir: str | None = None) -> DriveRequest:
        c = self.cfg
        return DriveRequest(params=self.model.params, disturbance=c.disturbance, payload_error=c.payload_error,
                            amplifier_tau_s=c.amplifier_tau_s, seed=c.seed, realtime=realtime,
                            run_dir=None if run_dir is None else str(run_dir),
                            period_ns=int(round(self.period_s * 1e9)), options=dict(c.drive_options))

    def drive(self, realtime: bool = True, run_dir: str | Path | None = None) -> Drive:
        """A new drive from the configured factory (validated: it must return a ``Drive``)."""
        try:
            d = csv_option("--disturbance", self.cfg.disturbance, self.make_drive,
                           self.drive_request(realtime, None if run_dir is None else str(run_dir)))
        except (ValidationError, SetupError):
            raise  # the factory's own one-line refusal of its settings
        except Exception as e:  # noqa: BLE001 -- any other failure of a user's factory, named, before anything starts
            raise OptionError("--drive", self.cfg.drive, f"its factory failed: {type(e).__name__}: {e}") from None
        if not isinstance(d, Drive):
            raise OptionError("--drive", self.cfg.drive, f"its factory returned {type(d).__name__}, "
                                                         "not a servo_loop.drive.Drive")
        return d

    def build_loop(self, clock, link, record, drive: Drive | None = None, **loop_changes) -> ServoLoop:
        """The loop of this run over the given seams (a new drive unless one is given)."""
        drive = drive if drive is not None else self.drive(realtime=clock.realtime)
        return ServoLoop(clock, drive, link, self.controller(), self.legs, record, self.loop_options(**loop_changes))
