"""Subcommands of ``spm``; each module defines command objects with ``name``, ``help``,
``add_arguments(parser)`` and ``run(args) -> exit code``."""

from . import bench, demo, drive_cmds, model_cmds, report_cmd, sim_cmd, study_cmd, sweep_cmd, system_cmds

ALL = [
    *model_cmds.COMMANDS,
    *sim_cmd.COMMANDS,
    *system_cmds.COMMANDS,
    *sweep_cmd.COMMANDS,
    *study_cmd.COMMANDS,
    *bench.COMMANDS,
    *demo.COMMANDS,
    *report_cmd.COMMANDS,
    *drive_cmds.COMMANDS,
]
