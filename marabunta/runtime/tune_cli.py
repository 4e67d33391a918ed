"""``marabunta tune --config robot.yaml``: Ziegler–Nichols relay tuning of the heading PID.

Opens the robot's ``ebot`` body (starting the emulated firmware when
``body.settings.emulate`` is true), runs the relay experiment on the spot, prints Ku,
Tu, the classic Ziegler–Nichols gains and the oscillation it saw, and writes the gains
to ``body.settings.gains_file`` (the old file kept as ``.bak``), which the body reads
at start-up.  ``--json`` prints one JSON object with Ku, Tu, Kp, Ti and Td instead.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from marabunta.errors import ConfigError, UsageError

if TYPE_CHECKING:
    from marabunta.config import RobotConfig

GAINS_KEY = "body.settings.gains_file"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune",
        help="Ziegler-Nichols relay tuning of the heading PID",
        description="Run a relay-feedback experiment (Åström–Hägglund) on the robot, emulated "
        "or real; measure the ultimate gain Ku and period Tu; write the classic "
        "Ziegler–Nichols PID gains (Kp = 0.6 Ku, Ti = Tu/2, Td = Tu/8) to the gains file "
        "that body.settings.gains_file names.  The robot turns on the spot by a few degrees.",
    )
    p.add_argument("--config", required=True, metavar="FILE", help="the robot's YAML config")
    p.add_argument("--json", action="store_true", help="print one JSON object: Ku Tu Kp Ti Td")
    p.add_argument(
        "--amplitude",
        type=float,
        default=1.2,
        metavar="RAD_S",
        help="relay amplitude d, a turn rate (default 1.2 rad/s)",
    )
    p.add_argument(
        "--hysteresis",
        type=float,
        default=0.0,
        metavar="DEG",
        help="relay hysteresis ε in degrees (default 0; raise it if the heading is noisy)",
    )
    p.add_argument("--cycles", type=int, default=10, help="steady cycles to measure (10)")
    p.add_argument("--max-time", type=float, default=60.0, metavar="S", help="give up after (60)")
    p.add_argument("--dry-run", action="store_true", help="measure and print; write nothing")
    p.add_argument(
        "--verify",
        action="store_true",
        help="then step the heading by 30° with the old and the new gains; show both",
    )
    p.set_defaults(handler=cmd_tune)


def load_for_tuning(path: str) -> tuple[RobotConfig, Path]:
    """The robot config and the gains file it names (resolved; it need not exist yet)."""
    from marabunta import config

    cfg = config.load(path)
    if cfg.body.backend != "ebot":
        got = cfg.body.backend
        raise ConfigError(path, "body.backend", f"tune drives an ebot body, got {got!r}")
    from marabunta.body.ebot.body import EbotOptions

    gains = cfg.options_of("body", EbotOptions).gains_file
    if not gains:
        raise ConfigError(
            path, GAINS_KEY, "must name the file tune writes the gains to (e.g. gains.yaml)"
        )
    gains_path = Path(gains).resolve()
    if config.PACKAGE_DIR in gains_path.parents:
        raise ConfigError(
            path,
            GAINS_KEY,
            f"resolves to {gains_path}, inside the marabunta package; copy the example out "
            f"first (cp {path} robot.yaml)",
        )
    return cfg, gains_path


def cmd_tune(args: argparse.Namespace) -> int:
    from marabunta.body import open_body
    from marabunta.control.autotune import RelaySettings, relay_experiment
    from marabunta.runtime.tune import (
        BodyPlant,
        TunableBody,
        gains_record,
        step_response,
        write_gains,
    )

    if not (math.isfinite(args.amplitude) and args.amplitude > 0):
        raise UsageError(f"--amplitude must be a positive turn rate, got {args.amplitude}")
    if not (math.isfinite(args.hysteresis) and args.hysteresis >= 0):
        raise UsageError(f"--hysteresis must be >= 0 degrees, got {args.hysteresis}")
    if args.cycles < 2:
        raise UsageError(f"--cycles must be at least 2, got {args.cycles}")
    if not args.max_time > 0:
        raise UsageError(f"--max-time must be positive, got {args.max_time}")
    cfg, gains_path = load_for_tuning(args.config)
    settings = RelaySettings(
        amplitude=args.amplitude,
        hysteresis=math.radians(args.hysteresis),
        cycles=args.cycles,
        max_time=args.max_time,
    )
    body = open_body(cfg.body.backend, cfg.robot.id, cfg.body_options, time.monotonic)
    if not isinstance(body, TunableBody):  # a plugin registered in the ebot body's place
        body.close()
        raise ConfigError(
            str(args.config), "body.backend", f"{type(body).__name__} has no heading loop to tune"
        )
    try:
        old = body.pid.gains
        plant = BodyPlant(body)
        result = relay_experiment(plant, settings)
        checks = []
        if args.verify:
            for name, g in (("before", old), ("tuned", result.gains)):
                checks.append((name, g, step_response(body, g, math.radians(30), 6.0)))
    finally:
        body.close()
    backup = None
    lag = plant.lag()
    if not args.dry_run:
        backup = write_gains(gains_path, gains_record(result, str(args.config), lag))
    if args.json:
        print(json.dumps(result.to_dict()))
        return 0
    show(result, settings, lag)
    for name, g, resp in checks:
        m = resp.metrics
        settle = f"{m.settling_time:.2f} s" if m.settled else "not settled"
        print(
            f"step 30°, {name} gains (Kp {g.kp:.3g}, Ti {g.ti:.3g} s, Td {g.td:.3g} s): "
            f"overshoot {m.overshoot:.0%}, {m.band:.0%} settling {settle}"
        )
    if args.dry_run:
        print("dry run: no gains file written")
    else:
        kept = f" (previous kept as {backup.name})" if backup else ""
        print(f"wrote {gains_path}{kept}; {GAINS_KEY} names it, so the body uses these gains")
    return 0


def show(result: Any, settings: Any, lag: float | None = None) -> None:
    """The human-readable report: cycles, Ku/Tu, gains, and a sketch of the last cycles."""
    from marabunta.control.autotune import loop_phase
    from marabunta.runtime.tune import sketch

    r = result
    n = len(r.cycles)
    print(
        f"relay: d = {r.d:g} rad/s, ε = {math.degrees(r.hysteresis):g}°; {n} cycles, "
        f"the last {r.steady} measured ({settings.settle_cycles} settling)"
    )
    print("  cycle  period (s)  amplitude (°)")
    for i, c in enumerate(r.cycles, 1):
        mark = "" if i > n - r.steady else "  (settling)"
        print(f"  {i:5d}  {c.period:10.3f}  {math.degrees(c.amplitude):13.2f}{mark}")
    print(
        f"relay cycle: Ku = {r.ku_relay:.3g} (rad/s)/rad, Tu = {r.tu_relay:.3f} s  "
        f"(a = {math.degrees(r.a):.2f}° fundamental, {math.degrees(r.a_peak):.2f}° peak)"
    )
    if r.bracketed:
        (t1, h1), (t2, h2) = r.points
        print(
            f"sampled loop: the cycle lasts whole samples, so the crossover (phase −180°) is "
            f"interpolated between it ({t1:.3f} s, {math.degrees(loop_phase(h1)):.1f}°) and "
            f"a square wave of {t2:.3f} s ({math.degrees(loop_phase(h2)):.1f}°)"
        )
    if lag is not None:
        print(f"commands left {lag * 1e3:.1f} ms (median) after their samples; Ku falls "
              "as this delay grows")  # fmt: skip
    print(f"Ku = {r.ku:.3g} (rad/s)/rad, Tu = {r.tu:.3f} s")
    g = r.gains
    print(f"Ziegler–Nichols PID: Kp = {g.kp:.3g}, Ti = {g.ti:.3f} s, Td = {g.td:.3f} s")
    # the last two measured cycles
    t0 = r.cycles[-2].start
    keep = r.t >= t0
    print(sketch(r.t[keep], r.e[keep], r.u[keep]))
