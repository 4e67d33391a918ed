"""Backend registry: lazy imports, error messages, option validation."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from marabunta.comms import registry
from marabunta.comms.base import Bus
from marabunta.comms.registry import (
    BACKENDS,
    get_backend,
    names,
    open_bus,
    options_class,
    register,
)
from marabunta.errors import CommsError, ConfigError, DependencyError, UsageError


@pytest.fixture(autouse=True)
def restore_registry() -> Iterator[None]:
    backends, loaded = dict(registry.BACKENDS), dict(registry.COMMS._loaded)
    yield
    registry.BACKENDS.clear()
    registry.BACKENDS.update(backends)
    registry.COMMS._loaded.clear()
    registry.COMMS._loaded.update(loaded)


def _modules_after(code: str) -> set[str]:
    probe = f"import json, sys\n{code}\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=60
    )
    return set(json.loads(out.stdout))


def test_importing_comms_imports_no_backend_or_optional_library() -> None:
    # Compare with a bare interpreter: .pth files may preload namespace stubs (``digi``).
    baseline = _modules_after("")
    loaded = _modules_after("import marabunta.comms\nassert marabunta.comms.has('udp')")
    new = loaded - baseline
    assert "marabunta.comms.registry" in new  # the probe did run
    forbidden = {
        "marabunta.comms.udp", "marabunta.comms.virtual", "serial", "digi.xbee", "numpy",
        "yaml", "socket", "selectors",
    }  # fmt: skip
    assert new.isdisjoint(forbidden), new & forbidden
    # listing every name reads the installed packages' entry points (importlib.metadata,
    # which imports socket through email), still without importing any backend
    listed = _modules_after("import marabunta.comms\nmarabunta.comms.names()") - baseline
    assert listed.isdisjoint(forbidden - {"socket", "selectors"}), listed & forbidden


def test_builtin_backends() -> None:
    assert names() == ["udp", "virtual", "xbee"]
    assert BACKENDS["udp"] == "marabunta.comms.udp:UdpBus"
    from marabunta.comms.udp import UdpBus, UdpOptions
    from marabunta.comms.virtual import VirtualBus, VirtualOptions

    assert get_backend("udp") is UdpBus and options_class("udp") is UdpOptions
    assert get_backend("virtual") is VirtualBus and options_class("virtual") is VirtualOptions


def test_unknown_backend_message() -> None:
    with pytest.raises(UsageError) as info:
        get_backend("x")
    assert str(info.value) == "unknown comms backend 'x' (known: udp, virtual, xbee)"
    with pytest.raises(UsageError, match="unknown comms backend 'x'"):
        open_bus("x", 1)


def write_module(tmp_path: Path, source: str) -> str:
    name = f"fake_backend_{uuid.uuid4().hex[:8]}"
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(source))
    return name


def test_missing_optional_dependency_at_import(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    module = write_module(
        tmp_path,
        """
        import marabunta_missing_radio_lib  # the optional dependency
        """,
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    register("radio", f"{module}:RadioBus")
    assert "radio" in names()
    with pytest.raises(DependencyError) as info:
        get_backend("radio")
    text = str(info.value)
    assert "\n" not in text
    assert "'radio'" in text and "marabunta_missing_radio_lib" in text
    assert text.endswith("pip install marabunta-missing-radio-lib")
    with pytest.raises(DependencyError):
        open_bus("radio", 1)


def test_pip_hint_uses_distribution_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    module = write_module(tmp_path, "import digi.xbee_not_there\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(registry.PIP_NAMES, "digi", "digi-xbee")
    register("xb", f"{module}:Bus")
    with pytest.raises(DependencyError, match=r"pip install digi-xbee$"):
        get_backend("xb")


def test_backend_raising_dependency_error_itself(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    module = write_module(
        tmp_path,
        """
        from marabunta.comms.base import Bus
        from marabunta.errors import DependencyError

        class LazyBus(Bus):
            def __init__(self, robot_id, options=None):
                super().__init__(robot_id, options)
                try:
                    import marabunta_missing_serial_lib  # noqa: F401
                except ImportError as err:
                    raise DependencyError("lazy needs x: pip install x") from err

            def _send(self, data): pass
            def _recv(self, timeout): return None
            def _close(self): pass
        """,
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    register("lazy", f"{module}:LazyBus")
    assert issubclass(get_backend("lazy"), Bus)  # import succeeds: the lib is imported late
    with pytest.raises(DependencyError, match="pip install x"):
        open_bus("lazy", 1)


def test_target_that_is_not_a_bus(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    module = write_module(tmp_path, "NotABus = int\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    register("bad", f"{module}:NotABus")
    with pytest.raises(UsageError, match="not a Bus subclass"):
        get_backend("bad")
    register("bad2", f"{module}:Missing")
    with pytest.raises(UsageError, match="not a Bus subclass"):
        get_backend("bad2")


def test_register_class_and_bad_targets() -> None:
    from marabunta.comms.virtual import VirtualBus

    register("sim", VirtualBus)
    assert get_backend("sim") is VirtualBus
    assert BACKENDS["sim"] == "marabunta.comms.virtual:VirtualBus"
    with pytest.raises(ValueError, match="module:Class"):
        register("x", "no_colon")
    with pytest.raises(TypeError):
        register("x", int)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        register("", "a:B")


def test_open_bus_validates_mapping_with_key_path() -> None:
    with pytest.raises(ConfigError) as info:
        open_bus("virtual", 1, {"drop_rate": 2.0}, file="robot.yaml")
    assert info.value.file == "robot.yaml" and info.value.key == "comms.settings.drop_rate"
    assert str(info.value).startswith("robot.yaml: comms.settings.drop_rate: must be in [0, 1]")
    with pytest.raises(ConfigError, match=r"comms\.settings\.bogus: unknown key"):
        open_bus("virtual", 1, {"bogus": 1})
    with pytest.raises(ConfigError, match=r"comms\.settings\.port: must be an integer"):
        open_bus("udp", 1, {"port": "47800"})


def test_open_bus_with_mapping_instance_or_default() -> None:
    from marabunta.comms.virtual import VirtualOptions

    channel = uuid.uuid4().hex
    with open_bus("virtual", 1, {"channel": channel, "max_queue": 5}) as a:
        assert a.options == VirtualOptions(channel=channel, max_queue=5)
        with open_bus("virtual", 2, VirtualOptions(channel=channel)) as b:
            b.send(b"hi")
            assert a.recv(timeout=1) == b"hi"
    assert a.closed and b.closed
    with open_bus("virtual", 3) as c:
        assert c.options == VirtualOptions()
    with pytest.raises(TypeError, match="VirtualOptions"):
        open_bus("virtual", 1, 42)


@pytest.mark.parametrize("robot_id", [-1, 0x10000, True, "1"])
def test_bad_robot_id(robot_id: object) -> None:
    with pytest.raises(UsageError, match="robot id"):
        open_bus("virtual", robot_id, {"channel": uuid.uuid4().hex})  # type: ignore[arg-type]


def test_direct_construction_checks_options() -> None:
    from marabunta.comms.virtual import VirtualBus, VirtualOptions

    with pytest.raises(ConfigError, match=r"comms\.settings\.max_queue"):
        VirtualBus(1, VirtualOptions(max_queue=0))


def test_closed_bus_raises_comms_error() -> None:
    bus = open_bus("virtual", 1, {"channel": uuid.uuid4().hex})
    bus.close()
    bus.close()
    with pytest.raises(CommsError, match="closed"):
        bus.send(b"x")
    with pytest.raises(CommsError, match="closed"):
        bus.recv(0)
