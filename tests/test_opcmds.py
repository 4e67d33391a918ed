"""Operator commands (``goto x y``, ``light x y``, ``stop``, ``rendezvous x y``): the OPERATOR
layout, signed by the lab like START; real UDP on loopback into a robot's loop, where the
behaviour gets each order once, between ticks; forged, stale, replayed and malformed ones
counted and dropped; an order a behaviour does not take is logged and the run goes on."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import socket
import struct
import threading
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path

import pytest
import yaml
from conftest import base_config

from marabunta import config
from marabunta.behaviour import HeadingConsensus
from marabunta.behaviour.base import Command as Steer
from marabunta.body import open_body
from marabunta.comms import codec, keys, registry
from marabunta.comms.codec import (
    COMMAND_CONTEXT,
    Command,
    CommandDecoder,
    CommandOp,
    CommandSender,
    encode_command,
    parse_command,
)
from marabunta.comms.labkey import LabSigner
from marabunta.errors import CodecError
from marabunta.geometry import Pose, RangeReading
from marabunta.lab.fleet.command import broadcast
from marabunta.lab.fleet.orders import handled, make_orders
from marabunta.lab.swarm.orders import parse_order
from marabunta.logs.jsonl import read_records
from marabunta.runtime.clock import Clock, ManualClock
from marabunta.runtime.service import RobotService
from marabunta.runtime.startup import open_runtime
from marabunta.runtime.timesync import ClockState

KEY = bytes(range(32))
LAB = LabSigner.generate()
ROGUE = LabSigner.generate()  # a pair a robot (a holder of the swarm key) made itself
T_ISSUE = 1_800_000_000_000_000_000
GOTO = Command(CommandOp.OPERATOR, target=0xFFFF, sender=65534, seq=9, t_wall_ns=T_ISSUE,
               name="goto", args=(("x", 1.3), ("y", -2.0)), cmd_id=77)  # fmt: skip


def _body(name: bytes, pairs: Sequence[tuple[int, float]], *, nargs: int | None = None,
          cmd_id: int = 77, t_ns: int = T_ISSUE) -> bytes:  # fmt: skip
    """An OPERATOR body packed by hand from the table in docs/wire-format.md."""
    slots = list(pairs) + [(0, 0.0)] * (4 - len(pairs))
    return (
        bytes([codec.VERSION, 2])
        + struct.pack("<H", 65534)
        + struct.pack("<I", 9)
        + struct.pack("<q", t_ns)
        + bytes([3, len(pairs) if nargs is None else nargs])
        + struct.pack("<H", 0xFFFF)
        + struct.pack("<I", cmd_id)
        + name.ljust(12, b"\0")
        + b"".join(struct.pack("<Bf", k, v) for k, v in slots)
    )


def _sealed(body: bytes, signer: LabSigner = LAB, key: bytes = KEY) -> bytes:
    signed = body + signer.sign(COMMAND_CONTEXT + body)
    return signed + hashlib.blake2s(signed, key=key, digest_size=8).digest()


def test_an_operator_frame_is_the_documented_128_bytes_and_reads_back() -> None:
    frame = encode_command(GOTO, KEY, LAB)
    assert len(frame) == 128
    assert frame[:56] == _body(b"goto", [(ord("x"), 1.3), (ord("y"), -2.0)])
    got = parse_command(frame, KEY, LAB.public_key)
    # f32 on the wire, read back to 7 digits: the 1.3 the lab typed, not 1.2999999523
    assert got == GOTO and got.args == (("x", 1.3), ("y", -2.0))
    assert got.to_json()["args"] == {"x": 1.3, "y": -2.0} and got.to_json()["op"] == "operator"
    halt = Command(CommandOp.OPERATOR, name="stop", cmd_id=1, t_wall_ns=T_ISSUE)
    assert parse_command(encode_command(halt, KEY, LAB), KEY, LAB.public_key).args == ()


@pytest.mark.parametrize(
    ("name", "args", "match"),
    [
        ("Goto", {"x": 1.0}, "name must be"),
        ("", {}, "name must be"),
        ("a" * 13, {}, "name must be"),
        ("1go", {}, "name must be"),
        ("goto", {"xx": 1.0}, "one letter"),
        ("goto", {"X": 1.0}, "one letter"),
        ("goto", dict.fromkeys("abcde", 1.0), "at most 4"),
        ("goto", {"x": math.nan}, "finite"),
        ("goto", {"x": 2e5}, "within"),
        ("goto", {"x": True}, "number"),
    ],
)
def test_orders_the_wire_cannot_carry_are_refused(name, args, match) -> None:
    with pytest.raises(CodecError, match=match):
        encode_command(Command(CommandOp.OPERATOR, name=name, args=tuple(args.items()),
                               cmd_id=1, t_wall_ns=T_ISSUE), KEY, LAB)  # fmt: skip


@pytest.mark.parametrize(
    "body",
    [
        _body(b"goto", [(ord("x"), 1.0)], nargs=5),  # more arguments than slots
        _body(b"goto", [(ord("x"), 1.0), (ord("y"), 2.0)], nargs=1),  # a used "unused" slot
        _body(b"Goto", [(ord("x"), 1.0)]),  # a name the lab cannot send
        _body(b"go\xffto", []),  # not ASCII
        _body(b"goto", [(ord("X"), 1.0)]),  # a key that is not a-z
        _body(b"goto", [(ord("x"), math.nan)]),
        _body(b"goto", [(ord("x"), math.inf)]),
        _body(b"goto", [(ord("x"), 3e5)]),
        _body(b"goto", [(ord("x"), 1.0), (ord("x"), 2.0)]),  # a key twice
        _body(b"goto", [], cmd_id=0),
    ],
)
def test_authentic_but_malformed_orders_are_counted_as_value(body: bytes) -> None:
    dec = CommandDecoder(KEY, LAB.public_key, wall=lambda: T_ISSUE * 1e-9)
    assert dec.decode(_sealed(body)) is None
    assert dec.stats["value"] == 1 and dec.stats["accepted"] == 0


class Recorder(HeadingConsensus):
    """Heading consensus that takes ``goto`` (and records every order it is offered, with
    the thread and how many steps it had taken)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.offered: list[tuple[str, dict, int, int]] = []
        self.steps = 0
        self.target: tuple[float, float] | None = None

    def on_command(self, name: str, args: Mapping[str, float]) -> bool:
        self.offered.append((name, dict(args), self.steps, threading.get_ident()))
        if name == "goto":
            self.target = (args["x"], args["y"])
            return True
        return False

    def step(self, t: float, own: Pose, neighbours: Mapping[int, Pose],
             obstacles: Sequence[RangeReading] = ()) -> Steer:  # fmt: skip
        self.steps += 1
        if self.target is not None:
            return Steer(math.atan2(self.target[1] - own.y, self.target[0] - own.x), 0.0)
        return super().step(t, own, neighbours, obstacles)


class Broken(HeadingConsensus):
    def on_command(self, name: str, args: Mapping[str, float]) -> bool:
        raise ZeroDivisionError("the original perimeter defence's stop")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _udp_robot(tmp_path: Path, groups: str = "per_sender"):  # type: ignore[no-untyped-def]
    """Robot 3 of a swarm on real loopback UDP, with the lab's public key: a runtime as
    ``marabunta run`` (and so the mock swarm) builds it; and the settings the lab sends to."""
    keys.generate_key(tmp_path / "swarm.key")
    group = f"239.{(uuid.uuid4().int % 200) + 20}.{uuid.uuid4().int % 250}.0"
    settings = {"groups": groups, "port": _free_port(), "interface": "127.0.0.1", "group": group}
    data = base_config(3, comms={"backend": "udp", "settings": settings})
    data["swarm"]["lab_public_key"] = LAB.public_text
    path = tmp_path / "robot-3.yaml"
    path.write_text(yaml.safe_dump(data))
    cfg = config.load(path)
    rt = open_runtime(cfg, clock=Clock(), run_id="op1")
    return rt, keys.load_key(cfg.key_path), settings


def _send(settings: dict, commands: list[Command], key: bytes, **kw) -> None:
    broadcast(commands, key=key, signer=kw.pop("signer", LAB), backend="udp",
              settings=settings, interval=0.0, sleep=lambda s: None, **kw)  # fmt: skip


def _until(rt, pred, ticks: int = 200) -> int:  # type: ignore[no-untyped-def]
    """Run ``rt``'s loop tick by tick (each tick's read first) until ``pred()``; return the
    ticks it took.  The frames are on loopback: the read before a tick finds them."""
    for n in range(ticks):
        if pred():
            return n
        rt.due()
    raise AssertionError("the condition never held")


def _records(rt) -> list[dict]:  # type: ignore[no-untyped-def]
    rt.finish({"robots": 1, "cpu_s": 0.0})
    return list(read_records(rt.summary.log_path))


def test_a_signed_goto_over_udp_reaches_the_behaviour_once_between_ticks(tmp_path) -> None:
    rt, key, settings = _udp_robot(tmp_path)
    cfg = rt.cfg
    rt.behaviour = beh = Recorder(cfg.neighbours, cfg.control.cruise_speed)
    rt.begin()
    _until(rt, lambda: beh.steps >= 3)
    orders = make_orders("goto", {"x": 1.5, "y": -2.25}, None)
    _send(settings, orders, key)  # five frames, as the lab sends them
    _until(rt, lambda: rt.on_command.__self__.decoder.stats["accepted"] >= 5)
    steps_at = beh.steps
    rt.due()
    rt.due()
    # once, with the arguments the lab sent, on the loop's own thread, between two steps
    assert [(n, a) for n, a, _, _ in beh.offered] == [("goto", {"x": 1.5, "y": -2.25})]
    _, _, step_no, thread = beh.offered[0]
    assert thread == threading.get_ident() and 3 <= step_no <= steps_at
    recs = _records(rt)
    events = [r for r in recs if r.get("event") == "operator_command"]
    assert len(events) == 1
    ev = events[0]
    assert ev["name"] == "goto" and ev["args"] == {"x": 1.5, "y": -2.25} and ev["taken"] is True
    assert ev["sender"] == 0xFFFE and ev["cmd_id"] == orders[0].cmd_id
    # the tick after the order steers to the point (atan2 from the pose, computed here)
    ticks = [r for r in recs if r["type"] == "tick"]
    after = [t for t in ticks if t["t_wall"] > ev["t_wall"]]
    assert after, "no tick after the order"
    t = after[0]
    assert t["target"] == pytest.approx(math.atan2(-2.25 - t["y"], 1.5 - t["x"]), abs=1e-5)
    footer = recs[-1]
    assert footer["operator"]["taken"] == 1 and footer["operator"]["repeats"] == 4
    assert footer["commands"]["accepted"] == 5


def test_forged_stale_replayed_and_mangled_orders_are_dropped_counted_and_the_run_goes_on(
    tmp_path: Path,
) -> None:
    rt, key, settings = _udp_robot(tmp_path, groups="shared")
    cfg = rt.cfg
    rt.behaviour = beh = Recorder(cfg.neighbours, cfg.control.cruise_speed)
    rt.begin()
    listener = rt.on_command.__self__
    stats = listener.decoder.stats
    goto = make_orders("goto", {"x": 1.0, "y": 1.0}, None)
    _send(settings, goto, key, signer=ROGUE, repeat=1)  # a robot's own "lab key"
    _send(settings, goto, bytes(32), repeat=1)  # another swarm's key
    stale = lambda: int((rt.clock.wall() - 30) * 1e9)  # noqa: E731
    _send(settings, make_orders("goto", {"x": 2, "y": 2}, None), key, repeat=1, wall_ns=stale)
    good = CommandSender(key, 0xFFFE, LAB).frame(make_orders("light", {"x": 3, "y": 4}, None)[0])
    with registry.open_bus("udp", 0xFFFE, {**settings, "groups": "shared"}) as lab_bus:
        lab_bus.send(good)
        lab_bus.send(good)  # the very frame, replayed
        lab_bus.send(good[:100])  # truncated
        lab_bus.send(bytes([codec.VERSION, 2]) + bytes(126))  # zeros: not tagged
    ticks0 = rt.summary.ticks
    _until(rt, lambda: stats["accepted"] + stats["replay"] >= 2 and stats["truncated"] >= 1)
    _until(rt, lambda: stats["tag"] >= 2)
    assert stats["signature"] == 1 and stats["tag"] == 2 and stats["stale"] == 1
    assert stats["replay"] == 1 and stats["truncated"] == 1 and stats["accepted"] == 1
    assert [(n, a) for n, a, _, _ in beh.offered] == [("light", {"x": 3.0, "y": 4.0})]
    rt.due()
    assert rt.summary.ticks > ticks0 and not rt.stopping
    recs = _records(rt)
    assert [r["name"] for r in recs if r.get("event") == "operator_command"] == ["light"]
    assert recs[-1]["type"] == "footer" and recs[-1]["commands"]["signature"] == 1


def test_an_order_the_behaviour_does_not_take_is_logged_and_journalled(tmp_path, caplog) -> None:
    rt, key, settings = _udp_robot(tmp_path)
    assert type(rt.behaviour) is HeadingConsensus  # the built-in: it takes no orders
    rt.begin()
    listener = rt.on_command.__self__
    caplog.set_level(logging.INFO, logger="marabunta.runtime.journal")
    _send(settings, make_orders("rendezvous", {"x": 0.5, "y": 0.5}, None), key)
    _until(rt, lambda: listener.desk.stats["ignored"] == 1)
    rt.behaviour = Broken(rt.cfg.neighbours, rt.cfg.control.cruise_speed)
    _send(settings, make_orders("stop", {}, None), key)
    _until(rt, lambda: listener.desk.stats["failed"] == 1)
    n = rt.summary.ticks
    rt.due()
    assert rt.summary.ticks == n + 1  # a behaviour's failure did not end the loop
    lines = [r.getMessage() for r in caplog.records if r.name == "marabunta.runtime.journal"]
    assert "robot 3: operator command rendezvous x=0.5 y=0.5 ignored by HeadingConsensus" in lines
    assert "robot 3: operator command stop failed in Broken" in lines
    events = [r for r in _records(rt) if r.get("event") == "operator_command"]
    assert [(e["name"], e["outcome"], e["taken"]) for e in events] == [
        ("rendezvous", "ignored", False),
        ("stop", "failed", False),
    ]
    assert events[0]["behaviour"] == "HeadingConsensus"


def test_an_idle_service_says_no_run_in_its_status_for_the_fleet(write_config, tmp_path) -> None:
    data = base_config(3)
    data["swarm"]["lab_public_key"] = LAB.public_text
    cfg = config.load(write_config(data))
    clock = ManualClock(0.0, wall_start=1.8e9)
    bus = registry.open_bus("virtual", 3, {"channel": uuid.uuid4().hex})
    body = open_body("sim", 3, cfg.body_options, clock=clock.monotonic)
    key = keys.load_key(cfg.key_path)
    svc = RobotService(cfg, clock=clock, bus=bus, body=body, key=key,
                       clock_probe=lambda: ClockState(True, "test"))  # fmt: skip
    sender = CommandSender(key, 65534, LAB, wall_ns=lambda: int(clock.wall() * 1e9))
    order = make_orders("goto", {"x": 1, "y": 2}, [3, 4])
    for _ in range(3):
        for cmd in order:
            svc.on_command(sender.frame(cmd))
    status = json.loads(svc.status_path.read_text())
    entry = handled({"service": status}, order[0].cmd_id)
    assert entry is not None and entry["outcome"] == "no_run" and entry["args"] == {"x": 1, "y": 2}
    assert status["operator"]["stats"]["no_run"] == 1
    assert svc.operator.stats["repeats"] == 2  # its own frame, twice more
    assert svc.operator.stats["other_robot"] == 3  # the frames addressed to robot 4
    assert svc.pending is None and svc.stats["scheduled"] == 0
    svc.body.close()
    svc.bus.close()


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("20:light:1.5:-2", (20.0, "light", (("x", 1.5), ("y", -2.0)))),
        ("0:stop", (0.0, "stop", ())),
        ("3.5:spread:r=0.25", (3.5, "spread", (("r", 0.25),))),
    ],
)
def test_swarm_command_option_parses(text, want) -> None:
    o = parse_order(text)
    assert (o.t, o.name, o.args) == want


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("light:1:2", "could not convert|T must"),
        ("-1:stop", "T must be"),
        ("5:light:1", "light takes X:Y"),
        ("5:spread:1", "must be KEY=NUMBER"),
        ("5:goto:1:nan", "finite"),
        ("5", "expected T:NAME"),
    ],
)
def test_swarm_command_option_mistakes_are_one_line(text, match) -> None:
    from marabunta.errors import UsageError

    with pytest.raises(UsageError, match=match) as err:
        parse_order(text)
    assert str(err.value).startswith(f"--command {text}: ") and "\n" not in str(err.value)
