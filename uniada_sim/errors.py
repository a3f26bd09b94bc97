"""The one base of every error that means bad input (a file, a field, a flag, a value a user gave),
as opposed to a bug: the command line prints it as one line naming the command, without a traceback."""


class UserError(Exception):
    """Mixed into each domain's error (``ScenarioError``, ``VictimError``, ``ArtifactError``, ...)."""
