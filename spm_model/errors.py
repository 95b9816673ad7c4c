"""The project's exception hierarchy: one vocabulary for bad input, from the model up to the command line.

Every error the project raises on purpose derives from :class:`SpmError`, and each also
derives from the built-in exception a caller would expect (as python-control's
``ControlArgument`` is a ``TypeError``), so ``except ValueError`` keeps working:

* :class:`ValidationError` (``ValueError``): a value outside what is allowed. It carries the
  parameter's ``name``, the ``value`` and ``allowed`` (what would be accepted), and its
  message names all three in one line. Two kinds:

  * :class:`ParameterError`: an invalid *model* parameter (geometry, masses, gains, limits);
  * :class:`OptionError`: an invalid run option, command-line argument, configuration entry
    or input file (``--duration``, ``--trajectory FILE.csv``, ``servo_config.json``).

* :class:`ArgumentTypeError` (``TypeError``): an argument of the wrong type handed to an API
  by code (a programming error, not user input).
* :class:`SetupError` (``RuntimeError``): valid settings that this machine cannot honour
  (a network namespace without root, a missing optional dependency, a transport that
  cannot be opened). Its message is one line saying what and why.

The command line prints a ``ValidationError`` or a ``SetupError`` as one line and exits
with code 2 before anything starts.
"""

from __future__ import annotations

__all__ = ["SpmError", "ValidationError", "ParameterError", "OptionError", "ArgumentTypeError", "SetupError"]


class SpmError(Exception):
    """Base of every error the project raises on purpose."""


class ValidationError(SpmError, ValueError):
    """A value outside what is allowed; the message names the parameter, the value and what is allowed.

    Parameters
    ----------
    name : str
        The parameter, option or field (``"--duration"``, ``"geometry.stroke_min_m"``).
    value : object
        The offending value, as given.
    allowed : str
        What would be accepted, as a phrase (``"must be a number of seconds in (0, 86400]"``).
    """

    def __init__(self, name: str, value, allowed: str):
        self.name = name
        self.value = value
        self.allowed = allowed
        super().__init__(f"parameter {name} = {value!r}: {allowed}")

    def renamed(self, name: str, value=None) -> "ValidationError":
        """The same error reported under another name (a list option for its item, say), same class."""
        return type(self)(name, self.value if value is None else value, self.allowed)


class ParameterError(ValidationError):
    """An invalid model parameter (geometry, rigid bodies, actuators, gains, limits)."""


class OptionError(ValidationError):
    """An invalid run option, command-line argument, configuration entry or input file."""


class ArgumentTypeError(SpmError, TypeError):
    """An argument of the wrong type handed to an API by code (a programming error)."""


class SetupError(SpmError, RuntimeError):
    """Valid settings that this machine cannot honour (permissions, a missing extra, a transport)."""
