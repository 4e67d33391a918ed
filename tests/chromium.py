"""Debian's Chromium, headless, driven over the DevTools protocol (CDP) by aiohttp's
WebSocket client: the tests of ``marabunta watch`` read the page a user sees.

The browser is started with ``--remote-debugging-port=0`` and tells on stderr where its
DevTools endpoint listens; a new page target is opened with ``/json/new`` and driven
with ``Page.navigate``, ``Runtime.evaluate`` and ``Page.captureScreenshot``.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import aiohttp

CANDIDATES = ("chromium", "chromium-browser", "google-chrome")


def find_chromium() -> str | None:
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


class Browser:
    """One headless Chromium process and one page of it, driven synchronously."""

    def __init__(self, width: int = 1280, height: int = 860) -> None:
        exe = find_chromium()
        if exe is None:
            raise RuntimeError("chromium is not installed (apt-get install chromium)")
        self._profile = tempfile.mkdtemp(prefix="marabunta-chromium-")
        args = [exe, "--headless=new", "--remote-debugging-port=0", "--no-first-run",
                "--no-default-browser-check", "--disable-gpu", "--disable-extensions",
                "--disable-background-networking", "--disable-dev-shm-usage",
                f"--user-data-dir={self._profile}", f"--window-size={width},{height}",
                "about:blank"]  # fmt: skip
        if os.geteuid() == 0:
            args.insert(1, "--no-sandbox")  # Chromium refuses to run as root otherwise
        self.proc = subprocess.Popen(
            args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
        )
        self.endpoint = self._endpoint()
        self._loop = asyncio.new_event_loop()
        self._id = 0
        self._session: aiohttp.ClientSession | None = None
        self._ws: aiohttp.ClientWebSocketResponse | None = None
        self._loop.run_until_complete(self._open())

    def _endpoint(self, timeout: float = 30.0) -> str:
        assert self.proc.stderr is not None
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            line = self.proc.stderr.readline()
            if not line and self.proc.poll() is not None:
                break
            m = re.search(r"DevTools listening on ws://([^/]+)/", line)
            if m:
                return m.group(1)
        self.close()
        raise RuntimeError("chromium did not open its DevTools endpoint")

    async def _open(self) -> None:
        self._session = aiohttp.ClientSession()
        async with self._session.put(f"http://{self.endpoint}/json/new?about:blank") as resp:
            target = await resp.json(content_type=None)
        self._ws = await self._session.ws_connect(target["webSocketDebuggerUrl"], max_msg_size=0)
        await self._call("Page.enable")
        await self._call("Runtime.enable")

    async def _call(self, method: str, **params: Any) -> dict[str, Any]:
        assert self._ws is not None
        self._id += 1
        mine = self._id
        await self._ws.send_str(json.dumps({"id": mine, "method": method, "params": params}))
        while True:
            msg = await self._ws.receive(timeout=30.0)
            if msg.type != aiohttp.WSMsgType.TEXT:
                raise RuntimeError(f"DevTools connection: {msg.type} {msg.data!r}")
            data = json.loads(msg.data)
            if data.get("id") == mine:
                if "error" in data:
                    raise RuntimeError(f"{method}: {data['error']}")
                return data.get("result", {})

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        return self._loop.run_until_complete(self._call(method, **params))

    def goto(self, url: str, timeout: float = 20.0) -> None:
        """Open ``url`` and wait until the page has loaded."""
        self.call("Page.navigate", url=url)
        self.wait_for(
            f"location.href === {json.dumps(url)} && document.readyState === 'complete'", timeout
        )

    def eval(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (JSON-able values)."""
        res = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in res:
            raise RuntimeError(f"{expression}: {res['exceptionDetails']}")
        return res["result"].get("value")

    def wait_for(self, expression: str, timeout: float, poll: float = 0.05) -> Any:
        """Poll ``expression`` until it is truthy; its value, or TimeoutError."""
        end = time.monotonic() + timeout
        while True:
            value = self.eval(expression)
            if value:
                return value
            if time.monotonic() > end:
                raise TimeoutError(f"{expression!r} still {value!r} after {timeout} s")
            time.sleep(poll)

    def screenshot(self, path: Path) -> Path:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        if getattr(self, "_loop", None) is not None and not self._loop.is_closed():

            async def shut() -> None:
                if self._ws is not None:
                    await self._ws.close()
                if self._session is not None:
                    await self._session.close()

            self._loop.run_until_complete(shut())
            self._loop.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        shutil.rmtree(self._profile, ignore_errors=True)
