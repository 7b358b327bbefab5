"""What a library prints to stdout, into our log instead (pymavlink prints its TCP retries)."""

from __future__ import annotations

import contextlib
import io
import logging


class LogLines(io.TextIOBase):
    """A stdout whose every finished line becomes a debug line of `log`, formatted by `fmt`
    (print writes a line in pieces)."""

    def __init__(self, log: logging.Logger, fmt: str):
        self.log, self.fmt, self._pending = log, fmt, ""

    def write(self, text: str) -> int:
        *lines, self._pending = (self._pending + text).split("\n")
        for line in filter(None, map(str.strip, lines)):
            self.log.debug(self.fmt, line)
        return len(text)


def stdout_to_log(log: logging.Logger, fmt: str) -> contextlib.redirect_stdout:
    """While inside: what is printed goes to `log` at debug level, a line at a time."""
    return contextlib.redirect_stdout(LogLines(log, fmt))
