"""Backend names -> bus classes, imported only when asked for.

Why lazy: a robot using the ``udp`` backend must not need (or pay for importing)
the libraries of other backends, e.g. a radio driver.  ``BACKENDS`` maps a name
to ``"module:Class"``; :func:`get_backend` imports it on first use and turns a
missing optional library into a :class:`DependencyError` with a pip hint.
"""

from __future__ import annotations

import importlib
import logging
import os
from collections.abc import Mapping
from typing import Any

from marabunta.comms.base import OPTIONS_FILE, OPTIONS_PATH, Bus
from marabunta.errors import ConfigError, DependencyError, UsageError
from marabunta.schema import Invalid, build

log = logging.getLogger(__name__)

BACKENDS: dict[str, str] = {
    "udp": "marabunta.comms.udp:UdpBus",
    "virtual": "marabunta.comms.virtual:VirtualBus",
}
"""Backend name -> ``"module:Class"`` of its :class:`Bus` subclass."""

PIP_NAMES: dict[str, str] = {
    "digi": "digi-xbee",
    "serial": "pyserial",
    "yaml": "pyyaml",
}
"""Top-level import name -> PyPI distribution name, where they differ."""

_loaded: dict[str, type[Bus]] = {}


def names() -> list[str]:
    """Registered backend names, sorted."""
    return sorted(BACKENDS)


def register(name: str, target: str | type[Bus]) -> None:
    """Register (or replace) backend ``name``: a ``"module:Class"`` string or a Bus subclass."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"backend name must be a non-empty string, got {name!r}")
    if isinstance(target, str):
        module, sep, attr = target.partition(":")
        if not (module and sep and attr):
            raise ValueError(f"backend target must look like 'module:Class', got {target!r}")
        _loaded.pop(name, None)
    elif isinstance(target, type) and issubclass(target, Bus):
        _loaded[name] = target
        target = f"{target.__module__}:{target.__qualname__}"
    else:
        raise TypeError(f"backend target must be 'module:Class' or a Bus subclass, got {target!r}")
    if name in BACKENDS and BACKENDS[name] != target:
        log.debug("comms backend %r re-registered: %s", name, target)
    BACKENDS[name] = target


def _pip_hint(missing: str | None) -> str:
    top = (missing or "").split(".")[0]
    if top == "marabunta":  # a broken registration, not something pip can fix
        return ""
    return PIP_NAMES.get(top, top.replace("_", "-"))


def get_backend(name: str) -> type[Bus]:
    """The Bus class of backend ``name``, importing its module on first use.

    Raises :class:`UsageError` for an unknown name and :class:`DependencyError`
    when the backend's module (or a library it imports) is not installed.
    """
    cls = _loaded.get(name)
    if cls is not None:
        return cls
    target = BACKENDS.get(name)
    if target is None:
        raise UsageError(f"unknown comms backend {name!r} (known: {', '.join(names())})")
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        pip = _pip_hint(err.name)
        why = f"No module named {err.name!r}" if err.name else str(err).splitlines()[0]
        hint = f"; install it with: pip install {pip}" if pip else ""
        raise DependencyError(f"comms backend {name!r} cannot be loaded ({why}){hint}") from err
    obj: Any = module
    for part in attr.split("."):
        obj = getattr(obj, part, None)
    if not (isinstance(obj, type) and issubclass(obj, Bus)):
        raise UsageError(f"comms backend {name!r}: {target} is not a Bus subclass")
    _loaded[name] = obj
    return obj


def options_class(name: str) -> type[Any]:
    """The frozen dataclass of backend ``name``'s options (``comms.settings``)."""
    return get_backend(name).Options


def open_bus(
    backend: str,
    robot_id: int,
    options: Mapping[str, Any] | Any | None = None,
    *,
    file: str | os.PathLike[str] = OPTIONS_FILE,
) -> Bus:
    """Open a bus of ``backend`` for ``robot_id``.

    ``options`` is the backend's ``Options`` instance, or a plain mapping
    (parsed YAML) validated with ``schema.build`` at key path ``comms.settings``;
    a bad value raises :class:`ConfigError` naming ``file`` and the key.
    """
    cls = get_backend(backend)
    if options is None or isinstance(options, Mapping):
        try:
            options = build(cls.Options, options or {}, OPTIONS_PATH)
        except Invalid as err:
            raise ConfigError(os.fspath(file), err.key, err.message) from None
    elif not isinstance(options, cls.Options):
        raise TypeError(
            f"comms backend {backend!r} needs {cls.Options.__name__} options or a mapping, "
            f"got {type(options).__name__}"
        )
    bus = cls(robot_id, options)
    log.info("opened %s comms bus for robot %d", backend, robot_id)
    return bus


__all__ = [
    "BACKENDS",
    "PIP_NAMES",
    "get_backend",
    "names",
    "open_bus",
    "options_class",
    "register",
]
