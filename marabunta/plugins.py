"""One lazy plug-in registry, shared by the comms buses, the bodies and the behaviours.

A :class:`Registry` maps a name (as written in a config) to ``"module:Class"``
and imports the module only when the name is first asked for, so a robot on
``udp`` never imports a radio library, and a robot with the ``sim`` body never
imports filterpy.  A missing optional library becomes a
:class:`~marabunta.errors.DependencyError` with the pip command to fix it.

Other packages add entries through an entry-point group (:data:`GROUPS`:
``marabunta.comms``, ``marabunta.bodies``, ``marabunta.behaviours``), read once,
when a name that is not built in is first asked for (or the names are listed):
a robot whose config names only built-ins never scans the installed packages.
A built-in name cannot be taken over by a plug-in (the plug-in is ignored, with
a warning).
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Mapping
from typing import Any, ClassVar, Generic, Protocol, TypeVar

from marabunta import schema
from marabunta.errors import ConfigError, DependencyError, UsageError

log = logging.getLogger(__name__)

T = TypeVar("T")

PIP_NAMES: dict[str, str] = {
    "digi": "digi-xbee",
    "serial": "pyserial",
    "yaml": "pyyaml",
    "filterpy": "filterpy",
}
"""Top-level import name -> PyPI distribution name, where they differ."""


def _pip_hint(missing: str | None) -> str:
    top = (missing or "").split(".")[0]
    if top in ("", "marabunta"):  # a broken registration, not something pip can fix
        return ""
    return PIP_NAMES.get(top, top.replace("_", "-"))


class BackendOptions(Protocol):
    """A backend's settings (``comms.settings``, ``body.settings``): a frozen dataclass
    that :func:`marabunta.schema.build` fills from the config, one class per backend."""

    __dataclass_fields__: ClassVar[dict[str, Any]]


class Registry(Generic[T]):
    """Backend name -> class, imported on first use.

    ``kind`` names the family in messages ("comms backend", "body backend");
    ``base`` is the class every entry must subclass; ``options_path`` is the key
    path of the backend's settings in a robot config.
    """

    def __init__(
        self,
        kind: str,
        base: type[Any],
        entries: Mapping[str, str],
        options_path: str,
        group: str | None = None,
    ) -> None:
        self.kind = kind
        self.base: type[Any] = base  # T, usually abstract (mypy: only a concrete type[T])
        self.entries: dict[str, str] = dict(entries)
        self.options_path = options_path
        self.group = group
        self._loaded: dict[str, type[T]] = {}
        self._discovered = group is None

    def discover(self) -> None:
        """Add the entry points of :attr:`group` (once): ``name = "module:Class"``."""
        if self._discovered or self.group is None:
            return
        self._discovered = True
        from importlib.metadata import entry_points

        for ep in entry_points(group=self.group):
            if ep.name in self.entries:
                if self.entries[ep.name] != ep.value:
                    log.warning(
                        "%s %r from entry point %s ignored: the name is taken by %s",
                        self.kind,
                        ep.name,
                        ep.value,
                        self.entries[ep.name],
                    )
                continue
            try:
                self.register(ep.name, ep.value)
            except (TypeError, ValueError) as err:
                log.warning("%s entry point %r ignored: %s", self.kind, ep.name, err)

    def has(self, name: str) -> bool:
        """Whether ``name`` is registered (the entry points are read only if it is not built in)."""
        if name not in self.entries:
            self.discover()
        return name in self.entries

    def names(self) -> list[str]:
        """Registered names, entry points included, sorted."""
        self.discover()
        return sorted(self.entries)

    def register(self, name: str, target: str | type[T]) -> None:
        """Register (or replace) ``name``: a ``"module:Class"`` string or a subclass."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"{self.kind} name must be a non-empty string, got {name!r}")
        if isinstance(target, str):
            module, sep, attr = target.partition(":")
            if not (module and sep and attr):
                raise ValueError(
                    f"{self.kind} target must look like 'module:Class', got {target!r}"
                )
            self._loaded.pop(name, None)
        elif isinstance(target, type) and issubclass(target, self.base):
            self._loaded[name] = target
            target = f"{target.__module__}:{target.__qualname__}"
        else:
            raise TypeError(
                f"{self.kind} target must be 'module:Class' or a {self.base.__name__} subclass, "
                f"got {target!r}"
            )
        if name in self.entries and self.entries[name] != target:
            log.debug("%s %r re-registered: %s", self.kind, name, target)
        self.entries[name] = target

    def get(self, name: str) -> type[T]:
        """The class of ``name``, importing its module on first use.

        Raises :class:`UsageError` for an unknown name and :class:`DependencyError`
        when the module (or a library it imports) is not installed.
        """
        cls = self._loaded.get(name)
        if cls is not None:
            return cls
        target = self.entries.get(name) if self.has(name) else None
        if target is None:
            raise UsageError(f"unknown {self.kind} {name!r} (known: {', '.join(self.names())})")
        module_name, _, attr = target.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:
            pip = _pip_hint(err.name)
            why = f"No module named {err.name!r}" if err.name else str(err).splitlines()[0]
            hint = f"; install it with: pip install {pip}" if pip else ""
            raise DependencyError(f"{self.kind} {name!r} cannot be loaded ({why}){hint}") from err
        except Exception as err:  # a plug-in's own bug at import: its name, not a traceback
            first = str(err).splitlines()[0] if str(err) else ""
            raise UsageError(
                f"{self.kind} {name!r} cannot be loaded: importing {module_name} raised "
                f"{type(err).__name__}{': ' + first if first else ''}"
            ) from err
        obj: Any = module
        for part in attr.split("."):
            obj = getattr(obj, part, None)
        if not (isinstance(obj, type) and issubclass(obj, self.base)):
            raise UsageError(
                f"{self.kind} {name!r}: {target} is not a {self.base.__name__} subclass"
            )
        self._loaded[name] = obj
        return obj

    def options_class(self, name: str) -> type[BackendOptions]:
        """The frozen dataclass of ``name``'s settings."""
        options: type[BackendOptions] = self.get(name).Options  # type: ignore[attr-defined]
        return options

    def build_options(self, name: str, options: Any, file: str) -> Any:
        """``options`` as ``name``'s Options: a mapping (parsed YAML) is validated, and a
        bad value raises :class:`ConfigError` naming ``file`` and the key."""
        cls = self.options_class(name)
        if options is None or isinstance(options, Mapping):
            try:
                return schema.build(cls, options or {}, self.options_path)
            except schema.Invalid as err:
                raise ConfigError(file, err.key, err.message) from None
        if not isinstance(options, cls):
            raise TypeError(
                f"{self.kind} {name!r} needs {cls.__name__} options or a mapping, "
                f"got {type(options).__name__}"
            )
        return options


GROUPS = {
    "comms": "marabunta.comms",
    "body": "marabunta.bodies",
    "behaviour": "marabunta.behaviours",
}
"""The entry-point group through which another package adds a comms bus, a body or a
behaviour (``[project.entry-points."marabunta.behaviours"]`` in its pyproject.toml)."""


__all__ = ["GROUPS", "PIP_NAMES", "BackendOptions", "Registry"]
