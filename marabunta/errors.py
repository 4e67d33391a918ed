"""The one exception tree of marabunta.

Every error marabunta raises on purpose derives from :class:`MarabuntaError`.
Library errors (``OSError``, ``serial.SerialException``, ``yaml.YAMLError``, …)
are converted at the boundary with ``raise ... from err`` so callers only ever
need to catch these::

    MarabuntaError
    ├── UserError                  a mistake the user can fix; the CLI exits 2, no traceback
    │   ├── ConfigError            a robot/swarm config file is wrong (names file and key path)
    │   ├── UsageError             a command-line argument is wrong
    │   ├── DependencyError        an optional dependency needed by a chosen backend is missing
    │   └── DeviceMismatch         a device answers but cannot serve as configured (radio payload
    │                              too small, wrong API mode or firmware)
    ├── RetryableError             a start-up failure a restart may fix; the CLI exits 75
    │   └── DeviceUnavailable      a port in use, a serial device or radio not there (yet)
    ├── CommsError                 a comms backend failed to open, send or receive
    ├── CodecError                 base of wire-format problems
    │   └── DecodeError            one received frame was rejected (carries ``reason``)
    ├── BodyError                  the robot body (simulated or real driver) failed
    ├── TuningError                the relay experiment saw no steady oscillation
    ├── LogWriteError              a run log cannot be written (the runtime names log.dir)
    ├── SwarmError                 a mock-swarm robot failed to start or finish, or began late
    ├── LogFormatError             a run log cannot be read by the analysis tools
    └── AnalysisError              a theory or analysis computation cannot be done as asked

``DecodeError`` never escapes a receive loop: decoders count the reason and drop
the frame.  ``UserError`` subclasses carry a one-line message fit for the CLI.
"""

from __future__ import annotations

EXIT_USER = 2
"""Exit status of a user mistake (bad config or argument): restarting cannot help."""

EXIT_INVALID = 3
"""Exit status of a measurement that ran but cannot be trusted (``marabunta swarm``: a run
that did not hold its clock, docs/experiment-vs-theory.md, "Valid runs")."""

EXIT_RETRY = 75
"""Exit status (``EX_TEMPFAIL``) of a start-up failure that a restart may fix."""


class MarabuntaError(Exception):
    """Root of every error marabunta raises on purpose."""


class UserError(MarabuntaError):
    """A mistake the user can fix; the CLI prints the message and exits with status 2."""


class ConfigError(UserError):
    """A configuration file is invalid.

    The message has the form ``<file>: <key.path>: <what was expected>, got <value>``.
    """

    def __init__(self, file: str, key: str, message: str) -> None:
        self.file = file
        self.key = key
        self.detail = message
        where = f"{file}: {key}: " if key else f"{file}: "
        super().__init__(where + message)


class UsageError(UserError):
    """A command-line argument is invalid."""


class DependencyError(UserError):
    """An optional dependency required by the selected backend is not installed."""


class DeviceMismatch(UserError):
    """A device is there and answers, but cannot work as configured (restarting cannot help)."""


class RetryableError(MarabuntaError):
    """A start-up failure that a later restart may fix; the CLI exits with :data:`EXIT_RETRY`.

    ``key`` optionally names the backend setting at fault (e.g. ``"port"``); the runtime
    prefixes the config file and section when it reports the error.
    """

    def __init__(self, message: str = "", *, key: str = "") -> None:
        self.key = key
        super().__init__(message)


class DeviceUnavailable(RetryableError):
    """A port is in use, or a serial device or radio is not (yet) there."""


class CommsError(MarabuntaError):
    """A comms backend failed (socket, radio or serial trouble); ``key`` as for RetryableError."""

    def __init__(self, message: str = "", *, key: str = "") -> None:
        self.key = key
        super().__init__(message)


class CodecError(MarabuntaError):
    """Base class of wire-format errors."""


class DecodeError(CodecError):
    """A received frame was rejected; ``reason`` is one of the decoder's counter names."""

    def __init__(self, reason: str, message: str = "") -> None:
        self.reason = reason
        super().__init__(message or reason)


class BodyError(MarabuntaError):
    """The robot body (simulator or hardware driver) failed; ``key`` as for RetryableError."""

    def __init__(self, message: str = "", *, key: str = "") -> None:
        self.key = key
        super().__init__(message)


class TuningError(MarabuntaError):
    """The relay-feedback experiment did not yield a steady oscillation to measure."""


class LogWriteError(MarabuntaError):
    """A run log cannot be created or written."""


class SwarmError(MarabuntaError):
    """A robot process of the mock swarm failed to start, crashed or hung."""


class LogFormatError(MarabuntaError):
    """A run log is malformed beyond what the readers tolerate."""


class AnalysisError(MarabuntaError):
    """A theory/analysis request cannot be computed (bad model parameters, etc.)."""
