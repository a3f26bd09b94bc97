"""The one base of every error that means bad input (a file, a field, a flag, a value a user gave),
as opposed to a bug: the command line prints it as one line naming the command, without a traceback;
and the one way of saying that a result is no measurement (:func:`warn`)."""


import sys


class UserError(Exception):
    """Mixed into each domain's error (``ScenarioError``, ``VictimError``, ``ArtifactError``, ...)."""


class UsageError(ValueError, UserError):
    """A job's arguments do not fit together (a condition, a file that exists, a victim without a folder)."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, after the run kept what it finished: the message says what is kept and how to go on (the
    command line prints it as one line and exits 130)."""


def warn(msg: str) -> None:
    """A result that is no measurement (a perturbation that rounds away, an ME of exactly 0), on stderr."""
    print(f"warning: {msg}", file=sys.stderr)
