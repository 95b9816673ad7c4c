"""Imported by the forkserver of ``tests.support.cli_cases`` only: load the kernels validating run options calls."""

from servo_loop.run_setup import RunConfig, RunSetup

RunSetup(RunConfig(duration_s=0.01))  # the trajectory's leg sampling and the simulated drive, once
