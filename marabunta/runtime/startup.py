"""Start-up: the one composition root of a robot (``run``, ``serve``, ``check``, the mock swarm).

:func:`open_parts` opens what a config names (the key, the bus, the body) with the
errors the CLI reports; :func:`build_runtime` builds on them the robot loop
(:class:`~marabunta.runtime.robot.RobotRuntime`: behaviour, decoder, neighbour table,
log writer); :func:`open_runtime` does both, as ``marabunta run`` and the mock swarm's
workers do.  A service (``marabunta serve``) opens the parts once and builds a runtime
on them for each run; ``marabunta check`` opens them and probes the log folder
(:func:`check_startup`), so whatever ``run`` refuses, ``check`` refuses alike.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from marabunta.body import Body, get_body, open_body
from marabunta.comms import keys, registry
from marabunta.comms.base import Bus
from marabunta.config import RobotConfig
from marabunta.errors import BodyError, CommsError, ConfigError, MarabuntaError, RetryableError
from marabunta.runtime.clock import Clock
from marabunta.runtime.notify import Notifier
from marabunta.runtime.robot import RobotRuntime
from marabunta.schema import join

Parts = tuple[bytes, Bus, Body]
"""What :func:`open_parts` opens: the swarm key, the bus and the body."""


def default_run_id(clock: Clock) -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(clock.wall()))


def _startup_error(cfg: RobotConfig, section: str, err: MarabuntaError) -> MarabuntaError:
    """A bus or body that failed to open, as the error the CLI reports: the file and key
    named, exit 75 if a restart may fix it (:class:`RetryableError`), else exit 2."""
    key = join(f"{section}.settings", getattr(err, "key", ""))
    if isinstance(err, RetryableError):
        return type(err)(f"{cfg.source}: {key}: {err}", key=key)
    return ConfigError(cfg.source, key, str(err))


def preload_parts(cfg: RobotConfig) -> None:
    """Import now every module opening ``cfg``'s bus and body will import.

    A robot started by the mock swarm calls this before it prints ``ready``: the
    launcher then sets the clock origin a short, fixed lead ahead, which only covers
    opening the parts, not importing a library as big as filterpy's scipy.  The errors
    are those :func:`open_parts` gives.
    """
    try:
        registry.get_backend(cfg.comms.backend).preload(cfg.comms_options)
    except (CommsError, RetryableError) as err:
        raise _startup_error(cfg, "comms", err) from err
    try:
        get_body(cfg.body.backend).preload(cfg.body_options)
    except (BodyError, RetryableError) as err:
        raise _startup_error(cfg, "body", err) from err


def open_parts(cfg: RobotConfig, clock: Clock) -> Parts:
    """Open what a robot needs at start-up, in the order ``run`` does: key, bus, body.

    ``run`` and ``check`` share this, so whatever ``run`` refuses here ``check`` refuses
    with the same message and exit status.
    """
    key = cfg.load_key()
    try:
        bus = registry.open_bus(cfg.comms.backend, cfg.robot.id, cfg.comms_options)
    except (CommsError, RetryableError) as err:
        raise _startup_error(cfg, "comms", err) from err
    try:
        body = open_body(cfg.body.backend, cfg.robot.id, cfg.body_options, clock=clock.monotonic)
    except (BodyError, RetryableError) as err:
        bus.close()
        raise _startup_error(cfg, "body", err) from err
    except BaseException:
        bus.close()
        raise
    return key, bus, body


def probe_log_dir(cfg: RobotConfig) -> None:
    """Check a run could write its log under ``log.dir``, then leave no trace.

    Creates the missing folders of ``log.dir``, a run folder in it and a file in that
    (what ``run`` creates), writes and syncs the file, then removes all it created.
    """
    target = cfg.log_dir
    created: list[Path] = []
    try:
        missing = [target, *target.parents]
        for folder in reversed(missing[: next(i for i, p in enumerate(missing) if p.exists())]):
            folder.mkdir()
            created.append(folder)
        run_dir = Path(tempfile.mkdtemp(prefix=".marabunta-check-", dir=target))
        created.append(run_dir)
        probe = run_dir / f"robot-{cfg.robot.id}.jsonl"
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND | os.O_CLOEXEC)
        try:
            os.write(fd, b"{}\n")
            os.fsync(fd)
        finally:
            os.close(fd)
            probe.unlink()
    except OSError as err:
        raise ConfigError(
            cfg.source, "log.dir", f"cannot write logs in {target}: {err.strerror or err}"
        ) from err
    finally:
        for folder in reversed(created):
            with contextlib.suppress(OSError):
                folder.rmdir()


def check_startup(cfg: RobotConfig) -> None:
    """Everything ``run`` checks before its first tick, without running: open the key,
    the bus and the body (then release them) and probe the log folder."""
    clock = Clock()
    _key, bus, body = open_parts(cfg, clock)
    try:
        probe_log_dir(cfg)
    finally:
        body.close()
        bus.close()


def build_runtime(
    cfg: RobotConfig,
    parts: Parts,
    *,
    clock: Clock,
    run_id: str | None = None,
    log_path: Path | None = None,
    notifier: Notifier | None = None,
    owns_devices: bool = True,
    header_extra: dict[str, Any] | None = None,
    on_command: Callable[[bytes, float | None], None] | None = None,
) -> RobotRuntime:
    """The robot loop of ``cfg`` on opened ``parts`` (see :class:`RobotRuntime` for the
    keyword arguments).

    With a ``run_id`` given (a service's run; every robot of a mock swarm shares one), the
    frames are tagged with that run's key (:func:`~marabunta.comms.keys.run_key`): robots
    of another run are not neighbours.  Without, the robot names its run by its own start
    time, and the swarm key itself tags the frames.  The header says which
    (``frame_key``)."""
    key, bus, body = parts
    return RobotRuntime(
        cfg,
        clock=clock,
        bus=bus,
        body=body,
        key=key if run_id is None else keys.run_key(key, run_id),
        run_id=run_id or default_run_id(clock),
        log_path=log_path,
        notifier=notifier,
        owns_devices=owns_devices,
        header_extra={"frame_key": "swarm" if run_id is None else "run", **(header_extra or {})},
        on_command=on_command,
    )


def open_runtime(
    cfg: RobotConfig,
    *,
    clock: Clock,
    run_id: str | None = None,
    log_path: Path | None = None,
    notifier: Notifier | None = None,
) -> RobotRuntime:
    """Open the parts a config names and build the runtime on them (``marabunta run``, the
    mock swarm's workers); the parts are closed again if the runtime cannot be built.  A
    config naming ``swarm.lab_public_key`` hears the lab's operator commands
    (:class:`~marabunta.runtime.operator.RunListener`)."""
    from marabunta.runtime.operator import run_listener

    key, bus, body = open_parts(cfg, clock)
    try:
        on_command, listener = run_listener(cfg, key, clock)  # the lab's operator commands
        rt = build_runtime(cfg, (key, bus, body), clock=clock, run_id=run_id, log_path=log_path,
                           notifier=notifier, on_command=on_command)  # fmt: skip
        if listener is not None:
            listener.attach(rt)
        return rt
    except BaseException:
        body.close()
        bus.close()
        raise


__all__ = [
    "Parts",
    "build_runtime",
    "check_startup",
    "default_run_id",
    "open_parts",
    "open_runtime",
    "preload_parts",
    "probe_log_dir",
]
