"""Why a path cannot be read as a recording. Every error names the path and what was expected;
all are ValueErrors, so a command line turns each into one line and a non-zero exit."""

from __future__ import annotations


class RecordingError(ValueError):
    """A path that cannot be read as a recording."""


class NotARecording(RecordingError):
    """The path holds nothing to replay; the message says what it holds."""


class UnknownFormat(RecordingError):
    """A format name no reader has."""


class SessionError(RecordingError):
    """A folder whose MCAP files are not one recording session (none, or several)."""


class NoDives(RecordingError):
    """A glider log in which no dive could be found; the message says what the log holds."""
