"""``marabunta fleet deploy|start|stop|status|collect --inventory fleet.yaml``, and the
operator commands ``fleet goto|light|rendezvous|halt|order`` (:mod:`.orders`).

Every sub-command works on all robots of the inventory (or ``--robots 1 3``) in
parallel, prints progress lines on stderr and one result table on stdout, and
exits 0 only if every robot succeeded (1 otherwise; 2 for a mistake in the
inventory or the arguments, with one line naming the file and key).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from marabunta.errors import UsageError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fleet",
        help="deploy, start, stop and collect a real swarm over ssh",
        description="Manage the robots of a fleet inventory over ssh (docs/fleet.md).",
    )
    fsub = p.add_subparsers(dest="fleet_command", metavar="ACTION", parser_class=type(p))
    fsub.required = True

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--inventory", required=True, type=Path, metavar="FILE")
        q.add_argument(
            "--robots", type=int, nargs="+", metavar="ID", help="only these robots (default: all)"
        )
        q.add_argument("--quiet", action="store_true", help="no progress lines")

    d = fsub.add_parser("deploy", help="install or update marabunta on every robot")
    common(d)
    d.add_argument("--wheel", type=Path, help="the wheel to install (default: built from --source)")
    d.add_argument("--source", type=Path, help="the marabunta checkout (default: this one)")
    d.add_argument("--wheelhouse", type=Path, help="offline install from these wheels")
    d.set_defaults(handler=cmd_deploy)

    s = fsub.add_parser("start", help="start a run on every robot at the same time T")
    common(s)
    s.add_argument("--run", help="run id (default: UTC time); 1-20 of A-Z a-z 0-9 . _ -")
    s.add_argument("--in", dest="lead", type=float, default=5.0, metavar="S",
                   help="start T this many seconds from now (default 5)")  # fmt: skip
    s.add_argument("--at", type=float, metavar="UNIX", help="start at this wall time instead")
    s.add_argument("--duration", type=float, default=0.0, metavar="S",
                   help="run length in seconds (default: until 'fleet stop')")  # fmt: skip
    s.add_argument("--frequency", type=float, help="leader frequency (Hz) for this run")
    s.add_argument("--k", type=int, help="ring degree for this run")
    s.set_defaults(handler=cmd_start)

    t = fsub.add_parser("stop", help="stop the run in progress on every robot")
    common(t)
    t.add_argument("--run", default="", help="only this run (default: whatever runs)")
    t.set_defaults(handler=cmd_stop)

    from marabunta.lab.fleet.orders import VERBS

    for verb, (name, params, text) in VERBS.items():
        o = fsub.add_parser(verb, help=text + " (an operator command)")
        common(o)
        for param in params:
            o.add_argument(param, type=float, metavar=param.upper())
        o.set_defaults(handler=cmd_order, order=name, params=params)
    o = fsub.add_parser("order", help="any operator command: NAME [KEY=NUMBER ...]")
    common(o)
    o.add_argument("order", metavar="NAME", help="the order (a-z 0-9 _, up to 12)")
    o.add_argument("pairs", nargs="*", metavar="KEY=NUMBER", help="arguments, one letter each")
    o.set_defaults(handler=cmd_order, params=None)

    st = fsub.add_parser("status", help="each robot's service, run and clock")
    common(st)
    st.set_defaults(handler=cmd_status)

    c = fsub.add_parser("collect", help="pull, verify and merge every robot's logs of a run")
    common(c)
    c.add_argument("--run", required=True, help="the run id")
    c.add_argument("--out", type=Path, default=Path("collected"), help="(default: collected/)")
    c.add_argument("--transient", type=float, default=0.0, metavar="S",
                   help="seconds after T left out of H_i")  # fmt: skip
    c.add_argument("--no-plot", action="store_true")
    c.set_defaults(handler=cmd_collect)


def _load(args: argparse.Namespace):
    from marabunta.lab.fleet import inventory
    from marabunta.lab.fleet.runner import Progress

    inv = inventory.load(args.inventory)
    return inv, inv.select(args.robots), Progress(quiet=args.quiet)


def _finish(outcomes, extra=()) -> int:
    from marabunta.lab.fleet.runner import table

    print(table(outcomes, extra))
    return 0 if all(o.ok for o in outcomes) else 1


def cmd_deploy(args: argparse.Namespace) -> int:
    import functools
    import tempfile

    from marabunta.lab.fleet import deploy
    from marabunta.lab.fleet.runner import for_each

    inv, robots, progress = _load(args)
    deploy.check_robot_configs(inv, robots)
    source = args.source or deploy.source_tree()
    house = args.wheelhouse or (inv.file(inv.lab.wheelhouse) if inv.lab.wheelhouse else None)
    if house is not None and not house.is_dir():
        raise UsageError(f"--wheelhouse {house}: no such folder")
    with tempfile.TemporaryDirectory(prefix="marabunta-wheel-") as tmp:
        wheel = args.wheel
        if wheel is None:
            print(f"building the wheel from {source}", file=sys.stderr)
            wheel = deploy.build_wheel(source, Path(tmp))
        elif not wheel.exists():
            raise UsageError(f"--wheel {wheel}: no such file")
        bundle = deploy.Bundle(source, wheel, house, inv.key_path)
        try:
            step = functools.partial(deploy.deploy_one, inv=inv, bundle=bundle)
            outcomes = for_each(robots, step, progress, inv.lab.jobs)
        finally:
            bundle.close()
    return _finish(outcomes)


def _broadcast(inv, commands) -> None:
    from marabunta.comms import keys, labkey
    from marabunta.errors import ConfigError, UserError
    from marabunta.lab.fleet.command import broadcast

    try:
        key = keys.load_key(inv.key_path)
    except UserError as err:
        raise ConfigError(str(inv.path), "swarm.key", str(err)) from err
    try:
        signer = labkey.load_lab_key(inv.lab_key_path)
    except UserError as err:
        raise ConfigError(str(inv.path), "swarm.lab_key", str(err)) from err
    comms = inv.swarm.comms
    broadcast(
        commands,
        key=key,
        signer=signer,
        backend=comms.backend,
        settings=comms.settings,
        issuer=inv.swarm.issuer,
    )


def cmd_start(args: argparse.Namespace) -> int:
    import functools

    from marabunta.comms.codec import Command, CommandOp, check_run_id
    from marabunta.errors import CodecError
    from marabunta.lab.fleet.ops import confirm_run
    from marabunta.lab.fleet.runner import for_each

    inv, robots, progress = _load(args)
    run_id = args.run or time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    try:
        check_run_id(run_id)
    except CodecError as err:
        raise UsageError(f"--run: {err}") from None
    if not args.duration >= 0:
        raise UsageError(f"--duration must be >= 0, got {args.duration}")
    if args.k is not None and not 1 <= args.k <= 255:
        raise UsageError(f"--k must be from 1 to 255, got {args.k}")
    ahead = args.lead if args.at is None else args.at - time.time()
    if not ahead >= 0.5:
        raise UsageError("the start time must be at least 0.5 s ahead (--in / --at)")
    freq = math.nan if args.frequency is None else args.frequency
    targets = [r.id for r in robots]
    t_at = math.nan

    def commands() -> list:
        # made once the bus is open: --in counts from when the frames go out
        nonlocal t_at
        t_at = args.at if args.at is not None else time.time() + args.lead
        if t_at < time.time() + 0.5:
            raise UsageError("the start time must be at least 0.5 s ahead (--in / --at)")
        cmd = Command(CommandOp.START, run_id, int(t_at * 1e9), args.duration, freq, args.k or 0)
        print(f"run {run_id}: start at {t_at:.3f} (in {t_at - time.time():.1f} s)", file=sys.stderr)
        if args.robots:
            return [Command(**{**_fields(cmd), "target": rid}) for rid in targets]
        return [cmd]

    _broadcast(inv, commands)
    step = functools.partial(confirm_run, run_id=run_id, want="started", wait=10.0)
    outcomes = for_each(robots, step, progress, inv.lab.jobs)
    code = _finish(outcomes, ("state",))
    print(f"run {run_id} starts at {t_at:.3f}")
    return code


def _fields(cmd) -> dict:
    import dataclasses

    return {f.name: getattr(cmd, f.name) for f in dataclasses.fields(cmd)}


def cmd_stop(args: argparse.Namespace) -> int:
    import functools

    from marabunta.comms.codec import Command, CommandOp
    from marabunta.lab.fleet.ops import confirm_run
    from marabunta.lab.fleet.runner import for_each

    inv, robots, progress = _load(args)
    _broadcast(inv, [Command(CommandOp.STOP, args.run)])
    step = functools.partial(confirm_run, run_id=args.run or None, want="stopped", wait=10.0)
    outcomes = for_each(robots, step, progress, inv.lab.jobs)
    return _finish(outcomes, ("state", "last run"))


def cmd_order(args: argparse.Namespace) -> int:
    """An operator command for the running behaviours; confirmed on each robot over ssh."""
    import functools

    from marabunta.lab.fleet.orders import confirm_order, make_orders, parse_pairs
    from marabunta.lab.fleet.runner import for_each

    if args.params is None:
        values = parse_pairs(args.pairs)
    else:
        values = {p: getattr(args, p) for p in args.params}
    orders = make_orders(args.order, values, args.robots)  # a bad order before the inventory
    inv, robots, progress = _load(args)
    _broadcast(inv, orders)
    step = functools.partial(confirm_order, cmd_id=orders[0].cmd_id)
    outcomes = for_each(robots, step, progress, inv.lab.jobs)
    return _finish(outcomes, ("state", "run", "order"))


def cmd_status(args: argparse.Namespace) -> int:
    from marabunta.lab.fleet.ops import status_one
    from marabunta.lab.fleet.runner import for_each

    inv, robots, progress = _load(args)
    outcomes = for_each(robots, status_one, progress, inv.lab.jobs)
    return _finish(outcomes, ("state", "run", "last run", "unit", "clock", "version"))


def cmd_collect(args: argparse.Namespace) -> int:
    import functools

    from marabunta.comms.codec import check_run_id
    from marabunta.errors import CodecError
    from marabunta.lab.fleet import collect
    from marabunta.lab.fleet.runner import for_each

    inv, robots, progress = _load(args)
    try:
        check_run_id(args.run)
    except CodecError as err:
        raise UsageError(f"--run: {err}") from None
    step = functools.partial(collect.pull_one, run_id=args.run, out=args.out)
    outcomes = for_each(robots, step, progress, inv.lab.jobs)
    by_id = {o.robot: o for o in outcomes}
    an = collect.analyse(args.out, args.run, by_id, transient=args.transient)
    report = collect.write_report(an, args.out, plot=not args.no_plot)
    code = _finish(outcomes, ("bytes", "ticks", "offset_ms", "H_i"))
    if an.response is not None:
        r = an.response
        print(f"H2 = {r.H2:.4f}, H2/N = {r.H2_over_N:.4f} over {r.t_end - r.t_start:.1f} s")
    if an.verdict is not None:
        if an.verdict.valid:
            print("valid: every robot held its clock over the window")
        else:
            print(f"NOT VALID: {'; '.join(an.verdict.problems)}")
    for p in an.problems:
        print(f"problem: {p}")
    print(f"report: {report}")
    return 1 if an.gaps else code  # H_i of a robot with a gap covers less than the run
