"""The exit codes of the commands that run the platform (``spm simulate``, ``spm launch``, ``spm demo``).

Documented in docs/experiments.md; light to import (the command line reads them before anything
heavy is loaded).
"""

EXIT_OK = 0  # the run ended at its end
EXIT_FAILED = 1  # a process failed (exit code not 0) or was left running
EXIT_BAD_INPUT = 2  # refused before anything started (one line names the option)
EXIT_SUPERVISOR_STOP = 3  # the supervisor stopped the platform
EXIT_ENDED_EARLY = 4  # a process ended the run early: a signal to it, a run-control message not the launcher's, ...
EXIT_INTERRUPTED = 130  # the user's Ctrl-C / SIGTERM to the launcher: everything stopped cleanly
