"""pyserial's handler for ``vebot://NAME``: the port of a :class:`vebot.VirtualEbot`."""

from __future__ import annotations

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

import vebot


class Serial(SerialBase):
    """A serial port whose other end is a virtual-clock emulated eBot (no file descriptor:
    the driver uses pyserial's read and write)."""

    def open(self) -> None:
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        name = str(self._port).split("://", 1)[1]
        link = vebot.LINKS.get(name)
        if link is None or link.closed:
            raise SerialException(f"no virtual eBot {name!r}")
        self.link = link
        self.is_open = True

    def close(self) -> None:
        self.is_open = False
        super().close()

    def _reconfigure_port(self) -> None:
        pass

    @property
    def in_waiting(self) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        return self.link.pending()

    def read(self, size: int = 1) -> bytes:
        if not self.is_open:
            raise PortNotOpenError()
        return self.link.read(size, self._timeout)

    def write(self, data: bytes) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        return self.link.write(bytes(data))

    def reset_input_buffer(self) -> None:
        self.link.reset_input()

    def reset_output_buffer(self) -> None:
        pass

    def flush(self) -> None:
        pass
