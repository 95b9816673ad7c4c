"""``spm demo``: the main job, the paper's 10 s experiment on the two-process real-time system."""

from __future__ import annotations


def spoiled_by_a_stall(summary: dict) -> dict | None:
    """The stall that made the supervisor stop this launch (``supervisor_stop_after_stall``), or None."""
    if summary.get("supervisor_stop_s") is None:
        return None
    return summary.get("supervisor_stop_after_stall") or None


class Demo:
    name = "demo"
    help = "run the main job (what make demo runs): spm launch of the paper's experiment, human-readable summary"

    def add_arguments(self, p):
        from ..run_args import add_drive_options, limited

        p.add_argument("--duration", type=limited("--duration"), default=10.0,
                       help="run length in seconds (default 10)")
        add_drive_options(p)
        p.add_argument("--attempts", type=limited("--attempts"), default=3,
                       help="runs at most, while a stall of this machine makes the supervisor stop the platform "
                            "(each such run is reported and its run directory kept; default 3, 1: never repeat)")

    def run(self, args, launch=None):
        from experiments.launch import LaunchOptions
        from servo_loop.run_setup import RunSetup

        from experiments.metrics import STOP_AFTER_STALL_S

        from .sim_cmd import stall_text
        from .system_cmds import launch_table

        if launch is None:
            from experiments.launch import launch
        from ..run_args import drive_options

        opts = LaunchOptions(duration_s=float(args.duration), drive=args.drive, drive_options=drive_options(args))
        RunSetup(opts)  # the trajectory over the run, validated before anything is printed or started
        print("spm demo: the paper's experiment (trajectory 21, disturbance 22.a, enhanced SMC, 64 kg) on the "
              "two-process system: a 1 ms servo and a 2-3 ms dynamics server over zenoh.\n", flush=True)
        from ..progress import ProgressLine

        attempts = int(args.attempts)
        for i in range(1, attempts + 1):
            line = ProgressLine(opts.duration_s, "demo ")
            decided = {}

            def on_summary(summary, i=i, line=line, decided=decided):
                line.done()
                st = spoiled_by_a_stall(summary)
                decided["again"] = st is not None and i < attempts and self._clean_exit(summary)
                if decided["again"]:
                    sup = summary.get("supervisor") or {}
                    print(f"run {i} of at most {attempts}: the supervisor stopped the platform at t = "
                          f"{summary['supervisor_stop_s']:.3f} s ({sup.get('reason')}), {stall_text(st)}"
                          + (f" ({st['stalled_ms']:.0f} ms of stalls in the {STOP_AFTER_STALL_S:g} s before)"
                             if st["stalls"] > 1 else "")
                          + f": {st['why']}. Its run directory is kept "
                          f"({summary.get('run_dir')}); running the experiment again.\n", flush=True)
                    return False  # no figures for a run this machine spoiled: the next attempt follows at once
                if i > 1:
                    print(f"(run {i}: the runs before it were stopped after stalls of this machine, see above)")
                print(launch_table(summary), flush=True)
                return True

            summary = launch(opts, on_summary=on_summary, progress=line.update_from_telemetry if line.enabled
                             else None)
            if not decided.get("again"):
                break
        from experiments.launch import exit_code

        return exit_code(summary)  # experiments.launch.EXIT_*: a supervisor stop is 3, documented

    @staticmethod
    def _clean_exit(summary: dict) -> bool:
        return summary.get("exit_codes") == {"servo": 0, "dynamics_server": 0} and not summary.get("left_running")


COMMANDS = [Demo()]
