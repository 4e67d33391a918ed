"""``marabunta swarm --watch``: the live page in a real headless Chromium, against a mock swarm.

What a user sees, read over the DevTools protocol (tests/chromium.py): the number of
robots heard (#robots-seen), the headings drawn moving as the leader rotates, the
running H²/N (#h2n) beside what ``marabunta swarm`` prints at the end and beside the
paper's definition computed from the run's logs, and a robot killed with SIGKILL marked
silent within two TTL.  Real time (robot processes on the swarm's clock): REALTIME group.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from chromium import Browser, find_chromium

from marabunta import defaults
from marabunta.lab.analysis.experiment import load_run, response

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        find_chromium() is None and not os.environ.get("CI"),
        reason="chromium not installed (apt-get install chromium; CI installs it)",
    ),
]

FREQUENCY = defaults.FREQUENCY  # Hz: the default, where the followers lock (H²/N near 1)
SPEEDUP = 5.0  # holds on a busy 2-core machine (x10 did not, beside two CPU hogs)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _screens(tmp: Path) -> Path:
    """Where screenshots go: $MARABUNTA_SCREENS if set, else the test's folder."""
    return Path(os.environ.get("MARABUNTA_SCREENS") or tmp)


class SwarmWithPage:
    """``marabunta swarm ... --watch PORT`` as a user runs it, in a process of its own."""

    def __init__(self, out: Path, *args: str, linger: float = 0.0) -> None:
        self.out = out
        out.mkdir(parents=True, exist_ok=True)
        self.port = _free_port()
        self.stdout = out / "stdout.txt"
        self.stderr = out / "stderr.txt"
        cmd = [sys.executable, "-m", "marabunta", "swarm", "--out", str(out / "run"),
               "--watch", str(self.port), "--watch-linger", str(linger), *args]  # fmt: skip
        with open(self.stdout, "wb") as so, open(self.stderr, "wb") as se:
            self.proc = subprocess.Popen(cmd, stdout=so, stderr=se)
        self.url = f"http://127.0.0.1:{self.port}/"

    def wait_page(self, timeout: float = 90.0) -> None:
        end = time.monotonic() + timeout
        while "watch: http" not in self.stderr.read_text():
            if self.proc.poll() is not None or time.monotonic() > end:
                raise AssertionError(f"no page: {self.stderr.read_text()[-2000:]}")
            time.sleep(0.05)

    def wait_output(self, text: str, timeout: float) -> str:
        end = time.monotonic() + timeout
        while text not in (out := self.stdout.read_text()):
            if self.proc.poll() is not None and text not in self.stdout.read_text():
                raise AssertionError(f"swarm ended without {text!r}: {self.stderr.read_text()}")
            if time.monotonic() > end:
                raise AssertionError(f"no {text!r} after {timeout} s")
            time.sleep(0.05)
        return out

    def state(self) -> dict:
        with urllib.request.urlopen(self.url + "api/state", timeout=5) as resp:
            return json.load(resp)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # the launcher stops its robots
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="module")
def chrome():
    browser = Browser()
    yield browser
    browser.close()


def _seen(browser: Browser) -> int:
    return int(browser.eval("document.getElementById('robots-seen').textContent"))


def test_page_of_the_main_job(chrome: Browser, tmp_path: Path) -> None:
    """The paper's 11 robots: all heard, headings moving, H²/N as printed at the end.

    The robots start aligned (``--start aligned``): the followers are locked from the
    start, so H²/N is far from 0 and a figure off by a factor (N + 1 for N, say) shows."""
    periods = 2
    swarm = SwarmWithPage(
        tmp_path,
        "--robots", "11", "--frequency", str(FREQUENCY), "--settle", "15",
        "--periods", str(periods), "--speedup", str(SPEEDUP), "--start", "aligned",
        linger=15.0,
    )  # fmt: skip
    try:
        swarm.wait_page()
        chrome.goto(swarm.url)
        chrome.wait_for("document.getElementById('robots-seen').textContent === '11'", 20)
        # the headings drawn move: the leader turns 2π·f·0.5 s·S = 0.63 rad in half a second
        first = chrome.wait_for("Object.keys(window.watch.drawn).length === 11 && "
                                "JSON.stringify(window.watch.drawn)", 5)  # fmt: skip
        time.sleep(0.5)
        second = chrome.eval("JSON.stringify(window.watch.drawn)")
        a, b = json.loads(first), json.loads(second)
        assert a.keys() == b.keys() == {str(i) for i in range(11)}
        turn = abs(math.remainder(b["0"] - a["0"], 2 * math.pi))
        assert turn > 0.3, f"the leader's drawn heading hardly moved: {a['0']} -> {b['0']}"
        moved = sum(abs(math.remainder(b[k] - a[k], 2 * math.pi)) > 0.05 for k in a)
        assert moved >= 9, f"only {moved} of 11 drawn headings moved in 0.5 s"
        chrome.screenshot(_screens(tmp_path) / "watch-11-robots.png")
        out = swarm.wait_output("H^2/N =", 120)
        # the run is over and the page lingers: its window is the run's last leader period
        page_h2n = float(chrome.wait_for("document.getElementById('h2n').textContent", 5))
        state = swarm.state()
    finally:
        swarm.stop()
    printed = float(out.split("H^2/N =")[1].split()[0])
    window = state["window"]
    assert window["source"] == "leader"
    assert window["seconds"] == pytest.approx(1 / FREQUENCY, rel=0.01)
    assert state["N"] == 10
    assert page_h2n == pytest.approx(state["h2n"], abs=5e-4)  # the page shows the JSON's
    # H²/N as the paper defines it, from the page's own H_i: N followers, H² = Σ H_i²
    assert state["h2n"] == pytest.approx(sum(h * h for h in state["H_i"].values()) / 10)
    print(f"page H²/N {page_h2n}, printed {printed}, H_i {state['H_i']}")
    # reference 1: the paper's H_i (lab.analysis, from the logs) over the page's window
    run_dir = next((tmp_path / "run" / "logs").iterdir())
    run = load_run(run_dir)
    last = response(run, window["t_start"], window["t_end"])
    # premise: far enough from 0 that a figure off by a factor 10/11 is off by over 0.01
    assert last.H2_over_N > 0.2, f"premise: the followers locked (H²/N {last.H2_over_N:.3f})"
    assert page_h2n == pytest.approx(last.H2_over_N, abs=0.01)
    for rid, h in last.H_i.items():
        assert state["H_i"][str(rid)] == pytest.approx(h, abs=0.02)
    # reference 2: what the swarm printed, over all `periods`: the page's one period differs
    # from it by as much as one period's H²/N differs from the whole window's in the logs
    t0, t1 = run.window
    whole = response(run, t0, t1).H2_over_N
    assert printed == pytest.approx(whole, abs=5e-4)
    p = (t1 - t0) / periods
    spread = max(abs(response(run, t0 + i * p, t0 + (i + 1) * p).H2_over_N - whole)
                 for i in range(periods))  # fmt: skip
    assert abs(page_h2n - printed) <= spread + 0.01, (page_h2n, printed, spread)


def _pid_of(config: Path) -> int:
    """The pid of the ``marabunta run`` process of ``config`` (our own swarm's child)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if str(config).encode() in argv and b"run" in argv:
            return int(entry.name)
    raise AssertionError(f"no process runs {config}")


def test_a_killed_robot_is_marked_silent_within_two_ttl(chrome: Browser, tmp_path: Path) -> None:
    speedup = 2.0
    swarm = SwarmWithPage(
        tmp_path, "--robots", "5", "--settle", "60", "--periods", "1", "--speedup", str(speedup)
    )
    try:
        swarm.wait_page()
        chrome.goto(swarm.url)
        chrome.wait_for("document.getElementById('robots-seen').textContent === '5'", 20)
        row = "document.querySelector('tr[data-id=\"3\"]')"
        assert chrome.eval(f"{row}.classList.contains('silent')") is False
        pid = _pid_of((tmp_path / "run" / "configs" / "robot-3.yaml").resolve())
        os.kill(pid, signal.SIGKILL)
        killed = time.monotonic()
        chrome.wait_for(f"{row} && {row}.classList.contains('silent')", 10, poll=0.02)
        took = time.monotonic() - killed
        assert _seen(chrome) == 4
        chrome.screenshot(_screens(tmp_path) / "watch-killed-robot.png")
    finally:
        swarm.stop()
    ttl_real = defaults.TTL / speedup  # the TTL is on the swarm's clock
    assert took <= 2 * ttl_real, f"marked silent {took:.2f} s after the kill (2 TTL {2 * ttl_real})"
    assert took >= 0.5 * ttl_real  # premise: it was heard until the kill, not silent before
