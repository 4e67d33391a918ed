"""``marabunta watch`` without a browser: the window's H_i against the paper's definition
(lab.analysis on the same samples, and the analytic cos of a fixed lag), the passive
listener on real loopback UDP, a stuck browser that never slows the others, and bad input.
"""

from __future__ import annotations

import asyncio
import json
import math
import random
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import aiohttp
import numpy as np
import pytest

from marabunta.comms import StateSender, keys, open_bus
from marabunta.comms.codec import StateMessage
from marabunta.lab.analysis.experiment import RobotTrack, RunData, response
from marabunta.lab.watch.cli import Source, Watch
from marabunta.lab.watch.state import SwarmState

KEY = bytes(range(32))


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _swarm_samples(f: float, lags: dict[int, float], seconds: float, rng: random.Random):
    """Frames of a leader rotating at ``f`` Hz and followers lagging it by ``lags`` (rad,
    plus a wobble), at about 10 Hz each with jitter and lost frames, in arrival order."""
    frames = []
    for rid in [0, *lags]:
        t = rng.uniform(0, 0.1)
        while t < seconds:
            lead = 2 * math.pi * f * t
            wobble = 0.0 if rid == 0 else 0.3 * math.sin(2 * math.pi * 0.37 * t + rid)
            heading = lead - lags.get(rid, 0.0) + wobble
            if rng.random() > 0.05:  # 5 % lost
                frames.append((t, rid, math.remainder(heading, math.tau)))
            t += rng.uniform(0.08, 0.12)
    frames.sort()
    return frames


def _msgs(frames):
    return [
        StateMessage(rid, 1, i + 1, round(1.7e9 * 1e9 + t * 1e9), h, float(rid), 0.0)
        for i, (t, rid, h) in enumerate(frames)
    ]


def _offline(frames, f: float, t0: float, t1: float):
    """lab.analysis's response on tracks built from the same samples."""
    tracks = {}
    for rid in sorted({r for _, r, _ in frames}):
        t = np.array([s[0] for s in frames if s[1] == rid]) + 1.7e9
        h = np.unwrap([s[2] for s in frames if s[1] == rid])
        tracks[rid] = RobotTrack(rid, "leader" if rid == 0 else "follower", t, h, {})
    return response(RunData(tracks, 0, f, "synthetic"), t0, t1)


def test_window_h_i_is_the_papers_time_average_of_cos_over_one_leader_period() -> None:
    rng = random.Random(7)
    f = 0.04
    lags = {1: 0.2, 2: 0.9, 3: 2.0, 4: -0.5}
    frames = _swarm_samples(f, lags, 80.0, rng)
    state = SwarmState(ttl=1.5)
    msgs = _msgs(frames)
    # batches of uneven size, each with several frames of one robot
    i = 0
    while i < len(msgs):
        n = rng.randrange(1, 60)
        state.ingest(msgs[i : i + n], 0.0)
        i += n
    snap = state.snapshot(0.0)
    w = snap["window"]
    assert w["source"] == "leader"
    assert w["seconds"] == pytest.approx(1 / f, rel=1e-3)  # from the rotation rate
    ref = _offline(frames, f, w["t_start"], w["t_end"])
    assert w["coverage"] == pytest.approx(min(ref.coverage.values()))
    assert w["coverage"] > 0.98  # 80 s heard: the whole window, but for a frame's gap
    assert snap["H_i"].keys() == {str(r) for r in lags}
    for rid, h in ref.H_i.items():
        assert snap["H_i"][str(rid)] == pytest.approx(h, abs=1e-6)
    assert snap["h2n"] == pytest.approx(ref.H2_over_N, abs=1e-6)
    # and the analytic value: a lag φ with a zero-mean wobble a averages J0(a)·cos φ
    j0 = float(np.mean(np.cos(0.3 * np.sin(np.linspace(0, 2 * np.pi, 10001)))))
    for rid, lag in lags.items():
        assert snap["H_i"][str(rid)] == pytest.approx(j0 * math.cos(lag), abs=0.03)


def test_a_window_heard_in_part_says_how_much() -> None:
    """A watcher started 10 s before the leader's newest frame, with a 25 s period: its
    H_i spans 10 s of the 25, and the window says so (the figure is not yet a period's)."""
    f = 0.04
    frames = [s for s in _swarm_samples(f, {1: 0.3}, 60.0, random.Random(5)) if s[0] >= 50.0]
    state = SwarmState(ttl=1.5, window=1 / f)
    state.ingest(_msgs(frames), 0.0)
    w = state.snapshot(0.0)["window"]
    ref = _offline(frames, f, w["t_start"], w["t_end"])
    assert w["coverage"] == pytest.approx(ref.coverage[1])
    assert 0.35 < w["coverage"] < 0.41


def test_the_ring_grows_to_hold_a_slow_leaders_whole_period() -> None:
    f = 0.005  # a 200 s period: 2000 samples at 10 Hz, past the first ring's 256
    frames = _swarm_samples(f, {1: 0.4}, 420.0, random.Random(3))
    state = SwarmState(ttl=1.5)
    msgs = _msgs(frames)
    for i in range(0, len(msgs), 200):
        state.ingest(msgs[i : i + 200], 0.0)
        state.snapshot(0.0)  # the page's rate: the ring grows as the period becomes known
    snap = state.snapshot(0.0)
    w = snap["window"]
    assert w["seconds"] == pytest.approx(1 / f, rel=1e-3)
    ref = _offline(frames, f, w["t_start"], w["t_end"])
    assert snap["H_i"]["1"] == pytest.approx(ref.H_i[1], abs=1e-6)


def test_robots_silent_past_the_ttl_are_marked_and_not_counted() -> None:
    state = SwarmState(ttl=1.5)
    state.ingest([StateMessage(i, 1, 1, 10**18, 0.1 * i, 0.0, 0.0) for i in range(5)], 10.0)
    state.ingest([StateMessage(i, 1, 2, 10**18 + 1, 0.1 * i, 0.0, 0.0) for i in (0, 1)], 11.0)
    snap = state.snapshot(12.0)
    silent = {r["id"]: r["silent"] for r in snap["robots"]}
    assert silent == {0: False, 1: False, 2: True, 3: True, 4: True}
    assert snap["robots_seen"] == 2
    ages = {r["id"]: r["age"] for r in snap["robots"]}
    assert ages[0] == pytest.approx(1.0) and ages[4] == pytest.approx(2.0)
    rel = {r["id"]: r["relative"] for r in snap["robots"]}
    assert rel[0] is None and rel[3] == pytest.approx(0.3)


@pytest.mark.parametrize("groups", ["shared", "per_sender"])
def test_the_listener_shows_only_frames_of_the_key_and_never_sends(groups: str) -> None:
    port = _free_port(socket.SOCK_DGRAM)
    base = f"239.{random.randrange(1, 255)}.{random.randrange(0, 250)}.0"
    settings = {"port": port, "group": base, "groups": groups}
    run_key = keys.run_key(KEY, "run-1")
    http = _free_port()
    watch = Watch(Source(run_key, "udp", settings, 4, 1.5), port=http, rate=20.0)
    senders = [open_bus("udp", rid, settings) for rid in range(4)]
    try:
        good = [StateSender(run_key, rid) for rid in range(3)]
        stranger = StateSender(KEY, 3)  # the swarm key itself, not this run's: rejected
        for tick in range(20):
            for rid, sender in enumerate(good):
                senders[rid].send(sender.next(0.5 * rid + 0.01 * tick, float(rid), 1.0))
            senders[3].send(stranger.next(1.0, 9.0, 9.0))
            time.sleep(0.01)
        end = time.monotonic() + 5
        while watch.state.frames < 60 and time.monotonic() < end:
            time.sleep(0.02)
        time.sleep(0.2)
        with urllib.request.urlopen(watch.url + "api/state", timeout=5) as resp:
            state = json.load(resp)
        stats = watch.listener.stats()
    finally:
        for bus in senders:
            bus.close()
        watch.stop()
    assert sorted(r["id"] for r in state["robots"]) == [0, 1, 2]
    assert state["robots_seen"] == 3
    assert state["decoder"]["tag"] == 20  # the stranger's frames, all dropped
    assert state["decoder"]["accepted"] == 60
    one = {r["id"]: r for r in state["robots"]}[2]
    assert one["heading"] == pytest.approx(1.0 + 0.19, abs=1e-6)
    assert (one["x"], one["y"]) == (2.0, 1.0)
    assert stats["bus"]["sent"] == 0  # passive: the watcher never sent a frame


async def _stuck_and_live(url: str, seconds: float) -> tuple[int, dict]:
    """A browser that opens the WebSocket and never reads, beside one that reads."""
    host, port = url.split("//")[1].strip("/").split(":")
    raw = socket.socket()
    raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a small window: stuck sooner
    raw.connect((host, int(port)))
    reader, writer = await asyncio.open_connection(sock=raw)
    writer.write(
        b"GET /ws HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    await writer.drain()
    assert b"101" in await reader.readline()  # upgraded; from here on it reads nothing
    got = 0
    async with aiohttp.ClientSession() as session, session.ws_connect(url + "ws") as ws:
        end = asyncio.get_running_loop().time() + seconds
        while (left := end - asyncio.get_running_loop().time()) > 0:
            try:
                msg = await ws.receive(timeout=left)
            except asyncio.TimeoutError:
                break
            if msg.type == aiohttp.WSMsgType.TEXT:
                got += 1
                last = json.loads(msg.data)
    writer.close()
    return got, last


def test_a_stuck_browser_never_slows_the_page_of_the_others() -> None:
    port = _free_port(socket.SOCK_DGRAM)
    settings = {"port": port, "group": f"239.255.{random.randrange(1, 255)}.9"}
    watch = Watch(Source(KEY, "udp", settings, 2000, 1.5), port=_free_port(), rate=10.0)
    # 2000 robots' states: each snapshot is a few hundred kB, so the stuck client's socket
    # buffers fill within a second or two
    msgs = [StateMessage(i, 1, 1, 10**18, 0.001 * i, float(i % 50), float(i // 50), )
            for i in range(2000)]  # fmt: skip
    watch.state.ingest(msgs, watch.clock.monotonic())
    try:
        got, last = asyncio.run(_stuck_and_live(watch.url, 3.0))
    finally:
        watch.stop()
    assert got >= 20, f"the live browser got {got} snapshots in 3 s at 10 a second"
    stuck = max(last["clients"], key=lambda c: c["dropped"])
    assert stuck["dropped"] >= 5  # the stuck one's stale snapshots were dropped, not queued
    assert stuck["sent"] < got  # it took only what the kernel's socket buffers held


def _cli(*args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "marabunta", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _one_line_exit_2(res: subprocess.CompletedProcess[str], *words: str) -> None:
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    for word in words:
        assert word in lines[0]


@pytest.mark.offclock
def test_a_missing_key_file_is_one_line_and_exit_2(tmp_path: Path) -> None:
    missing = tmp_path / "nokey.key"
    _one_line_exit_2(_cli("watch", "--key", str(missing)), str(missing), "not found")


@pytest.mark.offclock
def test_a_bad_inventory_is_one_line_naming_it_and_exit_2(tmp_path: Path) -> None:
    inv = tmp_path / "fleet.yaml"
    inv.write_text("robots:\n  1: {host: 'bad host!'}\n")
    _one_line_exit_2(_cli("watch", "--inventory", str(inv)), str(inv), "robots.1.host")


@pytest.mark.offclock
def test_a_port_in_use_is_one_line_and_exit_2(tmp_path: Path) -> None:
    key = tmp_path / "swarm.key"
    keys.generate_key(key)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        _one_line_exit_2(_cli("watch", "--key", str(key), "--port", str(port)), str(port), "in use")
        res = _cli("swarm", "--robots", "3", "--watch", str(port), "--out", str(tmp_path / "r"))
        _one_line_exit_2(res, str(port), "in use")
    assert not (tmp_path / "r").exists()  # refused before any robot started


def test_service_states_come_from_fleet_status_in_the_background(tmp_path: Path) -> None:
    """An inventory robot whose ssh port is closed: `fleet status` says unreachable, and the
    page says so, while the listener goes on (the poll never blocks it)."""
    key = tmp_path / "swarm.key"
    keys.generate_key(key)
    closed = _free_port()
    inv = tmp_path / "fleet.yaml"
    udp = _free_port(socket.SOCK_DGRAM)
    inv.write_text(
        f"swarm:\n  key: swarm.key\n  comms: {{backend: udp, settings: {{port: {udp}}}}}\n"
        f"defaults: {{port: {closed}, connect_timeout: 1}}\nrobots:\n  0: 127.0.0.1\n"
    )
    from marabunta.lab.fleet import inventory

    loaded = inventory.load(inv)
    src = Source(keys.load_key(key), "udp", {"port": udp}, 1, 1.5)
    watch = Watch(src, port=_free_port(), inventory=loaded)
    try:
        end = time.monotonic() + 20
        while watch.poller is not None and not watch.poller.states():
            assert time.monotonic() < end, "fleet status never answered"
            time.sleep(0.05)
        time.sleep(0.2)
        with urllib.request.urlopen(watch.url + "api/state", timeout=5) as resp:
            state = json.load(resp)
    finally:
        watch.stop()
    assert state["services"]["0"]["status"] == "unreachable"


def test_watch_a_robots_config_as_a_user_does(tmp_path: Path) -> None:
    """``marabunta watch --config robot-1.yaml --run-id RUN``, the command as a user types
    it, against a swarm in real time whose configs the launcher wrote (unmodified)."""
    out = tmp_path / "run"
    swarm = subprocess.Popen(
        [sys.executable, "-m", "marabunta", "swarm", "--robots", "3", "--speedup", "1",
         "--settle", "8", "--periods", "0.05", "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    port = _free_port()
    watch = None
    try:
        end = time.monotonic() + 60
        while not (out / "logs").is_dir() or not any((out / "logs").iterdir()):
            assert time.monotonic() < end and swarm.poll() is None, "the swarm did not start"
            time.sleep(0.05)
        run_id = next((out / "logs").iterdir()).name
        watch = subprocess.Popen(
            [sys.executable, "-m", "marabunta", "watch", "--config",
             str(out / "configs" / "robot-1.yaml"), "--run-id", run_id, "--port", str(port)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        seen = 0
        while seen < 3:
            assert time.monotonic() < end and watch.poll() is None, f"robots seen: {seen}"
            time.sleep(0.1)
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/state", timeout=2) as r:
                    state = json.load(r)
            except OSError:
                continue
            seen = state["robots_seen"]
        assert state["decoder"]["tag"] == 0 and state["bus"]["sent"] == 0
        watch.terminate()  # SIGTERM: a clean stop
        assert watch.wait(10) == 0
    finally:
        if watch is not None and watch.poll() is None:
            watch.kill()
            watch.wait()
        if swarm.poll() is None:
            swarm.send_signal(signal.SIGINT)  # the launcher stops its robots
            swarm.wait(30)
