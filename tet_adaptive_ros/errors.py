"""Exceptions with messages meant for users; the CLI prints them without a traceback."""


class TetAdaptiveError(Exception):
    """Base class of every error the package reports to a user.

    ``exit_code`` is the process exit status the CLI uses for it.
    """

    exit_code = 1


class InputError(TetAdaptiveError):
    """Bad user input: a missing or broken mesh, scene or stiffness description."""

    exit_code = 2


class TreeFileError(TetAdaptiveError):
    """A tree file that cannot be read, is truncated, or fails validation."""

    exit_code = 3


class SimulationError(TetAdaptiveError):
    """The simulator cannot proceed (e.g. it could not recover from divergence)."""

    exit_code = 4


class RecordingError(InputError):
    """A recording that cannot be written or read.

    An unwritable path, a full disk, a file that is not MCAP, is cut short, has another
    profile, or lacks what replay needs.
    """

    exit_code = 2


class RecordingExistsError(RecordingError):
    """A recording refused because its file exists and may not be replaced; ``path`` is that file.

    Its text is :func:`tet_adaptive_ros.record.writer.recording_exists`' in the writer's terms: a
    caller with options of its own (the node's ``record_path``, ``record_overwrite``) says it again
    in those, from ``path``.
    """

    def __init__(self, message, path):
        super().__init__(message)
        self.path = path


def exc_text(exc, limit=None):
    """Return ``str(exc)`` on one line (whitespace runs collapsed), cut to ``limit`` characters.

    For the "(why)" part of a one-line message built from a library's exception, whose text may
    span lines (YAML marks, numpy's header parser).
    """
    text = " ".join(str(exc).split())
    return text if limit is None else text[:limit]
