"""Exceptions that the CLI maps to exit codes.

``DpsrInputError`` means the user gave something unusable (exit code 2, one line, no traceback).
Anything else escaping a stage is a bug in dpsr (exit code 1).
"""


class DpsrInputError(Exception):
    """Bad input: a missing file, unreadable image, mismatched artifact, NaNs and so on."""


class ArtifactError(DpsrInputError):
    """An HDF5 artifact that is corrupt, of the wrong stage or schema, or computed from other inputs."""
