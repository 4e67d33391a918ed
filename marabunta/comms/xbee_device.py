"""Opening an XBee module and finding out what it is: the start-up half of the ``xbee`` bus.

:class:`DeviceOpener` opens the port through digi-xbee (``DigiMeshDevice`` or
``Raw802Device`` over the bus's framing serial port), reads the module's 64-bit address,
node id (``NI``), maximum payload (``NP``) and, on DigiMesh, broadcast repeats (``MT``),
and refuses a module whose payload cannot hold a state frame or whose API mode differs
from ``api_mode``.  A failed opening closes the device, so the port is never left locked.
The bus opens through it at start-up and again each time it reopens a lost port.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from marabunta import files
from marabunta.comms.codec import FRAME_SIZE
from marabunta.errors import CommsError, DeviceMismatch, DeviceUnavailable

if TYPE_CHECKING:
    from marabunta.comms.xbee import XBeeOptions

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class RadioInfo:
    """What the module said about itself at start-up."""

    address: str
    """64-bit address, 16 hex digits."""
    node_id: str
    max_payload: int
    """NP, bytes."""
    multi_transmit: int
    """MT: extra transmissions of each broadcast (0 on 802.15.4)."""
    api_mode: int


@dataclasses.dataclass(frozen=True)
class DeviceOpener:
    """Opens one bus's module, each time the same way; the callbacks are the bus's own."""

    lib: Any
    """The imported parts of digi-xbee (``xbee._Library``)."""
    options: XBeeOptions
    robot_id: int
    stats: dict[str, int]
    on_lost: Callable[[BaseException], None]
    """Called from the reader thread when the port fails."""
    on_serial_data: Callable[[bytes, bytes], None]
    """Called from the reader thread with each data frame, in the order they came."""
    on_data: Callable[[Any], None]
    """digi-xbee's data-received callback."""

    def open(self) -> tuple[Any, Any, RadioInfo]:
        """Open the module and read what it is; close it again on any failure.

        A port path that names no serial device (a directory, a regular file, /dev/null)
        is CommsError (exit 2: no restart fixes it); a missing or busy one is
        DeviceUnavailable (exit 75: the radio may be plugged in later)."""
        lib, opts = self.lib, self.options
        if "://" not in opts.port:  # a device path, not a pyserial URL
            try:
                files.check_serial_device(opts.port)
            except files.FileProblem as err:
                raise CommsError(f"radio port {opts.port} {err}", key="port") from None
        flow = {
            "none": lib.FlowControl.NONE,
            "hardware": lib.FlowControl.HARDWARE_RTS_CTS,
            "software": lib.FlowControl.SOFTWARE,
        }[opts.flow_control]
        port = lib.RadioPort(
            opts.baud,
            opts.port,
            flow_control=flow,
            timeout=0.2,
            stats=self.stats,
            on_lost=self.on_lost,
            on_data=self.on_serial_data,
        )
        devices = lib.devices
        kind = devices.DigiMeshDevice if opts.protocol == "digimesh" else devices.Raw802Device
        device = kind(comm_iface=port, _sync_ops_timeout=opts.timeout)
        where = f"radio on {opts.port}"
        exc = lib.exception
        try:
            try:
                device.open()
            except exc.InvalidOperatingModeException as err:
                if device.operating_mode == lib.OperatingMode.UNKNOWN:  # silent in every mode
                    raise DeviceUnavailable(
                        f"{where}: no answer at {opts.baud} baud; check power, BD and AP ({err})"
                    ) from err
                raise DeviceMismatch(
                    f"{where} is not in API mode ({err}); set AP={opts.api_mode}"
                ) from err
            except exc.TimeoutException as err:
                raise DeviceUnavailable(
                    f"{where}: no answer at {opts.baud} baud; check power, BD and AP ({err})"
                ) from err
            except exc.XBeeException as err:
                if "protocol" in str(err).lower():
                    raise DeviceMismatch(
                        f"{where} does not run {opts.protocol} firmware ({err})"
                    ) from err
                raise DeviceUnavailable(f"{where}: {err}") from err
            except OSError as err:  # serial.SerialException: no such port, or locked
                if files.not_a_terminal(err):
                    raise CommsError(
                        f"radio port {opts.port} is not a serial device (not a terminal)",
                        key="port",
                    ) from err
                raise DeviceUnavailable(f"cannot open {where}: {err}", key="port") from err
            info = self._read_info(device, where)
        except BaseException:
            close_quietly(device)
            raise
        device.add_data_received_callback(self.on_data)
        log.info(
            "robot %d: %s: %s NI %r, NP %d, API mode %d",
            self.robot_id,
            where,
            info.address,
            info.node_id,
            info.max_payload,
            info.api_mode,
        )
        return device, port, info

    def _read_info(self, device: Any, where: str) -> RadioInfo:
        lib, opts = self.lib, self.options
        exc = lib.exception
        mode = device.operating_mode
        api = {lib.OperatingMode.API_MODE: 1, lib.OperatingMode.ESCAPED_API_MODE: 2}.get(mode)
        if api != opts.api_mode:
            raise DeviceMismatch(
                f"{where} is in API mode {api if api else mode}, comms.settings.api_mode is "
                f"{opts.api_mode}; set AP={opts.api_mode} on the module or change api_mode"
            )
        address = str(device.get_64bit_addr())
        node_id = device.get_node_id() or ""
        try:
            np_ = int.from_bytes(device.get_parameter("NP", apply=False), "big")
            mt = 0
            if opts.protocol == "digimesh":
                try:
                    mt = int.from_bytes(device.get_parameter("MT", apply=False), "big")
                except exc.ATCommandException:
                    mt = 0
        except exc.TimeoutException as err:
            raise DeviceUnavailable(f"{where}: no answer to NP/MT ({err})") from err
        except exc.XBeeException as err:
            raise DeviceMismatch(f"{where}: cannot read its maximum payload NP ({err})") from err
        if np_ < FRAME_SIZE:
            raise DeviceMismatch(
                f"{where} ({address}, NI {node_id!r}) carries at most {np_} bytes per frame "
                f"(NP), a state frame needs {FRAME_SIZE}; turn encryption off (EE=0) or use "
                f"another firmware"
            )
        return RadioInfo(address, node_id, np_, mt, api)


def close_quietly(device: Any) -> None:
    """Close a digi-xbee device (stops its reader thread, releases the port), whatever state."""
    if device is None:
        return
    try:
        device.close()
    except Exception as err:  # the library raises anything from a half-dead port
        log.debug("closing the radio: %s", err)
