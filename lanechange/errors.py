"""The project's user-error types, in one leaf module that imports nothing of the project.

Every refusal of a user's input derives from :class:`UserError`; the command-line wrapper
(``lanechange.cli.run_cli``) prints its message as one line and exits with code 2.
"""

from __future__ import annotations


class UserError(ValueError):
    """Input from the user that the project refuses; printed as one line, exit code 2."""


class UsageError(UserError):
    """A bad command-line argument or combination of arguments."""


class ConfigError(UserError):
    """An invalid scenario configuration; the message names the key and the valid keys."""


class UnknownAgentError(UserError):
    """An agent name that is not registered; the message lists the valid ones."""


class SceneError(UserError):
    """A Scene tensor has the wrong shape, dtype or content; the message names the tensor."""


class PlannerInputError(UserError):
    """A planner input has the wrong shape, dtype or content; the message names the tensor."""


class DatasetError(UserError):
    """A missing, empty, corrupt, tampered or mismatched dataset; the message names the file and sample."""


class ModelFileError(UserError):
    """A model file (checkpoint, PPO zip) that is unreadable, incomplete, non-finite or unsafe; the message names it."""


class CleanFailure(RuntimeError):
    """A run that stops for a known reason (e.g. a non-finite loss); one line, exit code 1."""


class ActionError(ValueError):
    """An action passed to the env that is not finite, has the wrong shape or lies outside the action space."""
