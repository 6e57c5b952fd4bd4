"""`msbot devices` (what is attached), `msbot check` (does it stream, at what rate) and `msbot fake-xarm` (a stand-in
controller for trying the xArm path without an arm)."""
from __future__ import annotations

import json
import os

from ..errors import UserError
from ..format.spec import load_task
from .parsing import hardware_arguments


def register(sub):
    p = sub.add_parser("devices", help="list the cameras, audio inputs and the xArm this machine can reach")
    p.add_argument("--xarm-ip", default=os.environ.get("MSBOT_XARM_IP"),
                   help="look for the arm at this address ($MSBOT_XARM_IP)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_devices)

    p = sub.add_parser("check", help="stream every sensor of the setup for a few seconds: measured rates and drops")
    p.add_argument("--robot", choices=["xarm", "synthetic"], default="xarm",
                   help="xarm: the real setup (default); synthetic: a dry run of this check")
    p.add_argument("--task", default="pouring", help="the task whose modalities to check (default: pouring)")
    p.add_argument("--seconds", type=float, default=3.0, help="how long to stream (default 3)")
    p.add_argument("--json", action="store_true")
    hardware_arguments(p, "hardware (as msbot collect takes them)",
                       "the task's modalities to check beside the arm, comma-separated, or none (default: all)")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("fake-xarm", help="a stand-in xArm controller on this machine (the SDK's TCP protocol), "
                                         "moving the simulator's gripper: try --robot xarm without an arm")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1; ports 502, 30002)")
    p.add_argument("--task", default="pouring", help="the simulator scene it moves, or none: a bare point")
    p.add_argument("--latency-ms", type=float, default=0.0, help="delay every reply (a slow controller)")
    p.set_defaults(func=cmd_fake_xarm)


def cmd_devices(args):
    from ..record.devices.probe import find_devices
    found = find_devices(args.xarm_ip)
    if args.json:
        print(json.dumps(found, indent=2))
        return 0
    from rich.markup import escape

    from ..tables import Col, FitTable
    from ..tables import console as terminal
    console = terminal()
    table = FitTable(Col("kind", drop=1), Col("name"), Col("serial / device"), Col("modes", drop=2), title="cameras",
                     title_justify="left")
    for c in found["cameras"]:
        modes = c["modes"]
        shown = ", ".join(modes[:6]) + (f" (+{len(modes) - 6} more)" if len(modes) > 6 else "")
        table.add_row(c["kind"], escape(c["name"]), escape(c.get("serial") or c.get("device", "")), escape(shown))
    if found["cameras"]:
        table.print(console)
    if found["audio"]:
        table = FitTable(Col("index", "right"), Col("name"), Col("channels", "right", drop=1),
                         Col("default rate", "right", drop=2), title="audio inputs", title_justify="left")
        for a in found["audio"]:
            table.add_row(str(a["index"]), escape(a["name"]), str(a["channels"]), f"{a['default_rate']:g} Hz")
        table.print(console)
    arm = found["xarm"]
    if arm:
        if arm["reachable"]:
            codes = " ".join(x for x in (arm["error"], arm["warning"]) if x) or "no error or warning"
            console.print(f"[bold]xArm[/bold] {arm['ip']}: {arm['version']} (SN {arm['sn']}), state {arm['state']}, "
                          f"{codes}")
        else:
            console.print(f"[bold]xArm[/bold] {arm['ip']}: [red]not reachable[/red]: {arm['why']}")
    for note in found["notes"]:
        console.print(f"[dim]{note}[/dim]")
    return 0


def cmd_check(args):
    if args.seconds <= 0:
        raise UserError("--seconds must be positive")
    spec = load_task(args.task)
    from ..record.clock import Clock
    from ..record.devices.probe import check_streams
    from ..record.teleop import open_robot
    args.encodings = {}
    robot, sensors = open_robot(spec, spec.resolve_params({}), args)
    clock, connected = Clock(), []
    from ..tables import console as terminal
    console = terminal(stderr=args.json)
    try:
        with console.status(f"connecting to {robot.name}..."):
            robot.connect(clock)
            for s in sensors:
                s.connect(clock)
                connected.append(s)
        streams = robot.sensors() + sensors
        with console.status(f"streaming {', '.join(s.name for s in streams)} for {args.seconds:g} s..."):
            checks = check_streams(streams, clock, args.seconds)
        info = robot.info() if hasattr(robot, "info") else {}
    finally:
        for s in connected:
            try:
                s.disconnect()
            except Exception:
                pass
        robot.disconnect()
    rtt = getattr(robot.sensors()[0], "round_trips_ms", None) if robot.sensors() else None
    report = {"robot": robot.name, "arm": info, "streams": [c.as_dict() for c in checks],
              **({"round_trip_ms": _spread(rtt)} if rtt else {})}
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        _print_check(console, report)
    failed = [c for c in checks if not c.ok]
    if failed:
        raise UserError("; ".join(f"{c.name} ({c.device}): {c.error}" for c in failed))
    return 0


def _spread(values) -> dict:
    v = sorted(values)
    return {"n": len(v), "median": round(v[len(v) // 2], 1), "max": round(v[-1], 1)}


def _print_check(console, report):
    from rich.markup import escape

    from ..tables import Col, FitTable
    arm = report["arm"]
    if arm:
        console.print(f"[bold]{report['robot']}[/bold] {arm.get('ip', '')}: {arm.get('version', '')} "
                      f"error {arm.get('error', 0)} warning {arm.get('warning', 0)}")
    table = FitTable(Col("stream"), Col("device", drop=1), Col("frames", "right", drop=3),   # the rate says it
                     Col("rate (measured / expected)", "right"), Col("dropped", "right"),
                     Col("longest gap", "right", drop=2), Col("state"))
    for s in report["streams"]:
        rate, expected = s["rate_hz"], s["expected_hz"]
        low = s["frames"] and rate < 0.9 * expected
        unit = "Hz" if s["unit"] == "frames" else "samples/s"
        rate_text = f"{rate:.1f}/{expected:g} {unit}"
        table.add_row(escape(s["stream"]), escape(s["device"]), str(s["frames"]),
                      f"[yellow]{rate_text}[/yellow]" if low else rate_text,
                      f"[red]{s['dropped']}[/red]" if s["dropped"] else "0", f"{s['longest_gap_s'] * 1000:.0f} ms",
                      f"[red]{escape(s['error'])}[/red]" if s["error"] else "[green]ok[/green]")
    table.print(console)
    if "round_trip_ms" in report:
        r = report["round_trip_ms"]
        slow = r["median"] > 100
        console.print(f"xArm round trip: median {r['median']} ms, max {r['max']} ms over {r['n']} polls"
                      + (" [yellow](slow: the 5 Hz loop has 200 ms per step)[/yellow]" if slow else ""))


def cmd_fake_xarm(args):
    from ..record.devices.xarm_fake import serve
    task = None if args.task == "none" else load_task(args.task).sim or args.task
    try:
        serve(args.host, task, latency_s=args.latency_ms / 1000)
    except OSError as e:
        raise UserError(str(e)) from None
    return 0
