"""One error hierarchy for the whole project.

Every error a user can reach says what was wrong, with which file, and what to do. Subclasses also
inherit the matching builtin so callers can catch either.
"""


class BlissError(Exception):
    """Base class of every error this project raises on purpose."""


class ConfigError(BlissError, ValueError):
    """A configuration value or command-line argument is invalid."""


class ScanError(BlissError, ValueError):
    """A scan file cannot be used (unreadable, empty, non-finite, implausible...).

    `reason` is a short machine-friendly code (e.g. "unreadable", "too_few_points"), `path` the file.
    """

    def __init__(self, message: str, *, reason: str, path=None):
        super().__init__(message)
        self.reason = reason
        self.path = path


class TemplateError(BlissError, ValueError):
    """A template file is missing, stale or inconsistent."""


class WorkspaceError(BlissError, ValueError):
    """A workspace folder is missing, malformed, or locked by another run."""


class MeshError(BlissError, ValueError):
    """A mesh cannot be used for the operation asked (several components, degenerate or duplicate faces...)."""
