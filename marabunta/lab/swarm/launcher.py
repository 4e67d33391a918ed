"""The mock swarm: N ``marabunta run`` processes on one machine, talking over loopback UDP.

Robot 0 is the leader.  The launcher writes one YAML config per robot and a
fresh swarm key into the output folder, starts every robot as its own OS
process on the ``marabunta run`` code path with a shared clock origin and
speed-up, shows progress, and afterwards reads the logs back for the
collective response.  Only the body is simulated.

Layout of ``out``::

    swarm.key  configs/robot-<id>.yaml  logs/<run_id>/robot-<id>.jsonl
    logs/<run_id>/robot-<id>.stderr  response.json  headings.png
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marabunta import config as config_mod
from marabunta import defaults
from marabunta.comms import keys
from marabunta.errors import SwarmError, UsageError

log = logging.getLogger(__name__)


@dataclass
class SwarmSpec:
    """Parameters of one mock-swarm run."""

    out: Path
    robots: int = defaults.SWARM_SIZE
    k: int = defaults.SWARM_SIZE - 1
    frequency: float = defaults.FREQUENCY  # Hz
    periods: float = defaults.PERIODS  # measured leader periods
    settle: float = defaults.SETTLE  # s (clock time) run before the measured window
    speedup: float = defaults.SWARM_SPEEDUP
    period: float = defaults.PERIOD  # ΔT
    cruise_speed: float = defaults.CRUISE_SPEED
    ttl: float = defaults.TTL
    backend: str = "udp"
    comms_settings: dict[str, Any] = field(default_factory=dict)
    body_settings: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    run_id: str = ""

    def check(self) -> None:
        n = self.robots
        if not 2 <= n <= 1000:
            raise UsageError(f"--robots must be from 2 to 1000, got {n}")
        if self.k % 2 or not 2 <= self.k <= n - 1:
            raise UsageError(f"--k must be an even integer from 2 to {n - 1}, got {self.k}")
        if not 0 < self.frequency <= 10:
            raise UsageError(f"--frequency must be in (0, 10] Hz, got {self.frequency}")
        if not self.periods > 0:
            raise UsageError(f"--periods must be positive, got {self.periods}")
        if not 0 < self.speedup <= 1000:
            raise UsageError(f"--speedup must be in (0, 1000], got {self.speedup}")
        if self.settle < 0:
            raise UsageError(f"--settle must be >= 0, got {self.settle}")
        if not 0.001 <= self.period < self.ttl:
            raise UsageError(
                f"--period must be from 0.001 s to below the TTL ({self.ttl} s), got {self.period}"
            )

    @property
    def duration(self) -> float:
        """Clock seconds each robot runs: settle plus the measured periods."""
        return self.settle + self.periods / self.frequency


def robot_config(spec: SwarmSpec, rid: int) -> dict[str, Any]:
    """The YAML mapping of robot ``rid`` of a mock swarm."""
    comms = {"backend": spec.backend, "settings": dict(spec.comms_settings)}
    body = {"backend": "sim", "settings": {"seed": spec.seed * 1000 + rid, **spec.body_settings}}
    return {
        "robot": {"id": rid, "role": "leader" if rid == 0 else "follower"},
        "swarm": {"size": spec.robots, "key_file": "../swarm.key"},
        "leader": {"frequency": spec.frequency, "initial_heading": 0.0},
        "control": {"period": spec.period, "cruise_speed": spec.cruise_speed},
        "network": {"kind": "ring", "k": spec.k, "ttl": spec.ttl},
        "comms": comms,
        "body": body,
        "log": {"dir": "../logs"},
    }


class Swarm:
    """Start, watch and stop the robot processes of one mock-swarm run."""

    def __init__(self, spec: SwarmSpec) -> None:
        spec.check()
        self.spec = spec
        self.out = Path(spec.out)
        self.run_id = spec.run_id or time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        self.procs: dict[int, subprocess.Popen[bytes]] = {}
        self.start_at = math.nan
        self.config_paths: dict[int, Path] = {}

    @property
    def log_dir(self) -> Path:
        return self.out / "logs" / self.run_id

    def prepare(self) -> None:
        """Write the key and every robot's config; validate each config as a robot would."""
        spec = self.spec
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "configs").mkdir(exist_ok=True)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        keys.generate_key(self.out / "swarm.key", overwrite=True)
        if spec.backend == "udp":
            rng = random.Random(os.getpid() ^ time.time_ns())
            spec.comms_settings.setdefault("port", rng.randrange(20000, 60000))
            spec.comms_settings.setdefault(
                "group", f"239.255.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}"
            )
        for rid in range(spec.robots):
            path = self.out / "configs" / f"robot-{rid}.yaml"
            config_mod.dump(robot_config(spec, rid), path)
            config_mod.load(path)  # fail here, with the file named, not in 11 processes
            self.config_paths[rid] = path

    def start(self, ready_timeout: float = 120.0) -> None:
        """Start every robot process, wait until all are ready, then give them one clock origin.

        Each robot prints ``ready`` once it has imported everything and read its
        config, then reads the origin (unix time) from stdin; so a slow start of
        some processes (a loaded machine) never shortens anyone's run.
        """
        spec = self.spec
        if not self.config_paths:
            self.prepare()
        for rid, path in self.config_paths.items():
            cmd = [
                sys.executable,
                "-m",
                "marabunta",
                "run",
                "--config",
                str(path),
                "--run-id",
                self.run_id,
                "--duration",
                repr(spec.duration),
                "--speedup",
                repr(spec.speedup),
                "--start-from-stdin",
            ]
            with open(self.log_dir / f"robot-{rid}.stderr", "wb") as err:
                self.procs[rid] = subprocess.Popen(
                    cmd, stdout=subprocess.PIPE, stderr=err, stdin=subprocess.PIPE
                )
        end = time.time() + ready_timeout
        for rid, proc in self.procs.items():
            assert proc.stdout is not None
            ready, _, _ = select.select([proc.stdout], [], [], max(0.0, end - time.time()))
            line = proc.stdout.readline() if ready else b""
            if line.strip() != b"ready":
                self.terminate()
                raise SwarmError(f"robot {rid} did not start: {self._stderr_tail(rid)}")
        # a moment for every robot to open its bus and body before the origin
        self.start_at = time.time() + 0.5
        for proc in self.procs.values():
            assert proc.stdin is not None
            proc.stdin.write(f"{self.start_at!r}\n".encode())
            proc.stdin.close()
        log.info("started %d robots, run %s, origin %.3f", spec.robots, self.run_id, self.start_at)

    def _stderr_tail(self, rid: int) -> str:
        path = self.log_dir / f"robot-{rid}.stderr"
        text = path.read_text(errors="replace") if path.exists() else ""
        return text.strip()[-600:] or "(no output)"

    def elapsed(self) -> float:
        """Clock seconds since the common origin (negative before it)."""
        return (time.time() - self.start_at) * self.spec.speedup

    def running(self) -> int:
        return sum(p.poll() is None for p in self.procs.values())

    def wait(
        self,
        progress: Callable[[float, int], None] | None = None,
        poll: float = 0.25,
        expect_dead: Collection[int] = (),
    ) -> None:
        """Wait for every robot to finish; ``progress(fraction, running)`` is called meanwhile.

        A robot that exits non-zero is an error unless its id is in ``expect_dead``.
        """
        deadline = (
            time.time() + self.spec.duration / self.spec.speedup + 30.0 + 0.5 * len(self.procs)
        )
        while self.running():
            if progress is not None:
                progress(min(1.0, max(0.0, self.elapsed() / self.spec.duration)), self.running())
            if time.time() > deadline:
                self.terminate()
                raise SwarmError("robots did not finish in time; terminated them")
            time.sleep(poll)
        if progress is not None:
            progress(1.0, 0)
        failed = {
            rid: p.returncode
            for rid, p in self.procs.items()
            if p.returncode != 0 and rid not in expect_dead
        }
        if failed:
            rid, code = next(iter(failed.items()))
            raise SwarmError(
                f"{len(failed)} robot(s) failed (robot {rid} exit {code}): {self._stderr_tail(rid)}"
            )

    def terminate(self, grace: float = 5.0) -> None:
        """SIGTERM every robot (they stop cleanly), then SIGKILL stragglers."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        end = time.time() + grace
        for p in self.procs.values():
            try:
                p.wait(max(0.0, end - time.time()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def write_manifest(self) -> Path:
        """``run.json`` beside the logs: the run's parameters and its measured window."""
        t0, t1 = self.window()
        spec = self.spec
        manifest = {
            "run_id": self.run_id,
            "kind": "mock-swarm",
            "robots": spec.robots,
            "k": spec.k,
            "frequency_hz": spec.frequency,
            "periods": spec.periods,
            "settle": spec.settle,
            "speedup": spec.speedup,
            "period": spec.period,
            "seed": spec.seed,
            "clock_origin_wall": self.start_at,
            "window": {"t_start": t0, "t_end": t1},
        }
        path = self.log_dir / "run.json"
        path.write_text(json.dumps(manifest, indent=2) + "\n")
        return path

    def window(self) -> tuple[float, float]:
        """The measured window on the logs' (accelerated) wall clock."""
        t0 = self.start_at + self.spec.settle
        return t0, t0 + self.spec.periods / self.spec.frequency


def run_swarm(
    spec: SwarmSpec, progress: Callable[[float, int], None] | None = None
) -> tuple[Swarm, Any, Any]:
    """Run a whole mock swarm and return (swarm, run data, response)."""
    from marabunta.lab.analysis.experiment import load_run, response

    swarm = Swarm(spec)
    swarm.prepare()
    swarm.start()
    try:
        swarm.wait(progress)
    except BaseException:
        swarm.terminate()
        raise
    t0, t1 = swarm.window()
    swarm.write_manifest()
    run = load_run(swarm.log_dir)
    return swarm, run, response(run, t0, t1)
