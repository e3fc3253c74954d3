"""``halo_hw``: hardware bring-up: the Dynamixel bus, the ESCs and the thrust curve.

Subcommands (``halo_hw SUBCOMMAND --help`` for each one's inputs, outputs and formats):

- ``scan``: the servos on a Dynamixel bus (id, model, firmware, baud), one line each.
- ``set-id OLD NEW`` / ``set-baud ID BAUD``: a servo's EEPROM (torque off, disarmed, after a
  typed confirmation), verified by a ping at the new id / baud.
- ``calibrate --form NAME | --angles A,...``: the joint offsets with the ring held in a known
  form, written to the config file's ``dynamixel.offsets``.
- ``move JOINT ANGLE``: one joint, slowly (Profile Velocity ``--speed``), within its limits.
- ``spin ESC FRACTION``: one ESC at a command fraction for at most 3 s, propellers off, after a
  typed confirmation; through the link board (the board's watchdog stops it if this stops).
- ``fit CSV``: the thrust curve T(u) = c0 + c1 u + c2 u^2 from load-cell rows (command, thrust
  N), written to the config file's ``hardware_bridge.thrust_curve``.

Every subcommand that moves anything (``set-id``, ``set-baud``, ``move``, ``spin``) refuses while
the flight controller is armed (``flight_controller/armed``, when ROS is available: the node
entry point passes the query) or the link board reports its ESCs armed (a board heartbeat
heard on the bridge's link). Settings come from the config file (``--config``, default the
installed ``halo.yaml``): the ``dynamixel`` section (port, baud, ids, offsets, signs, models),
the robot block (joint range, servo speed) and the ``hardware_bridge`` section (the link).

Exit codes: 0 done; 1 failed (no answer, a write or a verification failed, a bad fit); 2 usage
or config error; 3 refused (armed, not confirmed, outside the limits, torque on).

No rclpy and no ROS clock here: wall time only paces the hardware I/O (``time.monotonic``).
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from halo_ros.core.config import Config, ConfigError, load_config
from halo_ros.hardware.bridge import BridgeParams, ThrustCurve
from halo_ros.hardware.dynamixel import (
    BAUD_RATES,
    CONTROL_TABLES,
    POSITION_CENTRE,
    POSITION_MODE,
    POSITION_UNIT,
    DynamixelParams,
    joint_to_ticks,
    signed,
    speed_to_units,
    ticks_to_joint,
    unsigned,
)
from halo_ros.hardware.protocols.messages import (
    FLAG_ESC_ARMED,
    ROLE_BOARD,
    ROLE_BRIDGE,
    BoardStatus,
    EscTelemetry,
    Heartbeat,
    MotorCommand,
)
from halo_ros.hardware.protocols.registry import PROTOCOLS, uses_serial_link
from halo_ros.hardware.transport import LinkError, open_transport

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_REFUSED = 0, 1, 2, 3
#: s: the longest spin.
SPIN_MAX = 3.0
#: Hz: motor commands during a spin (the board's watchdog trips after 0.3 s without one).
SPIN_RATE = 50.0
#: Pings of a servo before it counts as not answering, and tries of a register read (both
#: only ask: a status packet lost or late on a busy USB adapter is asked again).
PING_TRIES = 3
#: rad: a move is done this close to the target.
MOVE_TOLERANCE = 0.02
#: The section and key the subcommands write.
DYNAMIXEL_SECTION, BRIDGE_SECTION = "dynamixel", "hardware_bridge"


class Refused(Exception):
    """Not done on purpose (armed, not confirmed, outside the limits): exit 3."""


class Failed(Exception):
    """Tried and failed (no answer, write or verification failed): exit 1."""


@dataclass
class Env:
    """The tool's outside world: ``out`` prints a line, ``ask`` reads a typed answer,
    ``armed_query(timeout_s)`` asks ROS whether the flight controller is armed (None: no ROS
    or no answer), ``clock`` / ``sleep`` pace the I/O (wall, monotonic)."""

    out: Callable[[str], None] = print
    ask: Callable[[str], str] = input
    armed_query: Callable[[float], bool | None] | None = None
    clock: Callable[[], float] = time.monotonic
    sleep: Callable[[float], None] = time.sleep
    notes: list[str] = field(default_factory=list)


# --- config file edits ------------------------------------------------------------------------

def _flow(value: Any) -> str:
    return yaml.safe_dump(value, default_flow_style=True, width=10_000).strip()


def set_section_values(text: str, section: str, values: Mapping[str, Any], why: str) -> str:
    """``text`` (a halo.yaml) with ``values`` set in ``section``'s ``ros__parameters``, each
    one line in flow style with the comment ``# why``; other lines (and comments) kept. A key
    already there is replaced (with its continuation lines); a missing section is appended."""
    lines = text.splitlines()
    start = next((i for i, ln in enumerate(lines) if re.match(rf"^{re.escape(section)}:\s*", ln)),
                 None)
    new = [f"    {k}: {_flow(v)}  # {why}" for k, v in values.items()]
    if start is None:
        block = ["", f"{section}:", "  ros__parameters:", *new]
        return "\n".join([*lines, *block]) + "\n"
    end = next((i for i in range(start + 1, len(lines))
                if lines[i] and not lines[i].startswith((" ", "#"))), len(lines))
    body = lines[start + 1:end]
    params_at = next((i for i, ln in enumerate(body) if ln.strip() == "ros__parameters:"), None)
    if params_at is None:
        body.insert(0, "  ros__parameters:")
        params_at = 0
    out: list[str] = []
    skip_indent: int | None = None
    for ln in body:
        indent = len(ln) - len(ln.lstrip())
        if skip_indent is not None and ln.strip() and indent > skip_indent:
            continue  # a continuation line of a replaced key
        skip_indent = None
        m = re.match(r"^(\s+)([A-Za-z_][A-Za-z0-9_]*):", ln)
        if m and m.group(2) in values and len(m.group(1)) == 4:
            skip_indent = 4
            continue
        out.append(ln)
    at = next(i for i, ln in enumerate(out) if ln.strip() == "ros__parameters:") + 1
    out[at:at] = new
    return "\n".join([*lines[:start + 1], *out, *lines[end:]]) + "\n"


def write_values(path: Path, section: str, values: Mapping[str, Any], why: str,
                 env: Env) -> None:
    """Set ``values`` in ``section`` of the config file ``path`` (created when missing) and
    check the result loads (ConfigError otherwise, the file untouched)."""
    text = path.read_text() if path.exists() else ""
    new = set_section_values(text, section, values, why)
    if text:
        try:
            from halo_ros.core.config import config_from_dict

            config_from_dict(yaml.safe_load(new), str(path))
        except (ConfigError, yaml.YAMLError) as exc:
            raise Failed(f"{path}: the edited file would not load: {exc}") from exc
    path.write_text(new)
    env.out(f"wrote {section}: {', '.join(values)} to {path}")


# --- the Dynamixel port -----------------------------------------------------------------------

class ServoPort:
    """One Protocol 2.0 port through ``dynamixel_sdk`` for the bring-up subcommands (single
    servos by id, any model of the control tables)."""

    def __init__(self, device: str, baud: int) -> None:
        from halo_ros.hardware.dynamixel import _sdk

        self.sdk = _sdk()
        self.device, self.baud = device, baud
        self.port = self.sdk.PortHandler(device)
        self.ph = self.sdk.PacketHandler(2.0)
        try:
            ok = self.port.openPort() and self.port.setBaudRate(baud)
        except OSError as exc:
            raise Failed(f"cannot open {device}: {exc}") from exc
        if not ok:
            raise Failed(f"cannot open {device} at {baud} baud")

    def close(self) -> None:
        self.port.closePort()

    def set_baud(self, baud: int) -> None:
        if not self.port.setBaudRate(baud):
            raise Failed(f"cannot set {self.device} to {baud} baud")
        self.baud = baud

    def broadcast(self) -> dict[int, tuple[int, int]]:
        """id -> (model number, firmware) of every servo that answers a broadcast ping."""
        found, _ = self.ph.broadcastPing(self.port)
        return {int(i): (int(v[0]), int(v[1])) for i, v in found.items()}

    def ping(self, dxl_id: int) -> int | None:
        """The model number of ``dxl_id``, None when it does not answer ``PING_TRIES`` pings
        (a status packet lost or late on a busy USB adapter is asked again)."""
        for _ in range(PING_TRIES):
            model, res, _ = self.ph.ping(self.port, dxl_id)
            if res == self.sdk.COMM_SUCCESS:
                return int(model)
        return None

    def table(self, dxl_id: int) -> Any:
        number = self.ping(dxl_id)
        if number is None:
            raise Failed(f"servo id {dxl_id} does not answer on {self.device} at {self.baud} "
                         f"baud")
        for t in CONTROL_TABLES.values():
            if t.model_number == number:
                return t
        raise Failed(f"servo id {dxl_id}: unknown model number {number}")

    def read(self, dxl_id: int, name: str, table: Any) -> int:
        """Register ``name`` of ``dxl_id`` (signed), asked up to ``PING_TRIES`` times (a READ
        changes nothing); a write is never repeated."""
        addr, size = table.address(name), table.width(name)
        fn = {1: self.ph.read1ByteTxRx, 2: self.ph.read2ByteTxRx, 4: self.ph.read4ByteTxRx}[size]
        for _ in range(PING_TRIES):
            value, res, _ = fn(self.port, dxl_id, addr)
            if res == self.sdk.COMM_SUCCESS:
                return signed(int(value), size)
        raise Failed(f"read of {name} from id {dxl_id}: {self.ph.getTxRxResult(res)}")

    def write(self, dxl_id: int, name: str, value: int, table: Any) -> None:
        addr, size = table.address(name), table.width(name)
        fn = {1: self.ph.write1ByteTxRx, 2: self.ph.write2ByteTxRx,
              4: self.ph.write4ByteTxRx}[size]
        res, err = fn(self.port, dxl_id, addr, unsigned(int(value), size))
        if res != self.sdk.COMM_SUCCESS:
            raise Failed(f"write of {name} to id {dxl_id}: {self.ph.getTxRxResult(res)}")
        if err:
            raise Failed(f"write of {name} to id {dxl_id}: {self.ph.getRxPacketError(err)}")


# --- the link board ---------------------------------------------------------------------------

class BoardLink:
    """The bridge's link to the board (``hardware_bridge`` section: transport and URL), opened
    as the bridge end: heartbeats out, the board's flags and telemetry in."""

    def __init__(self, params: BridgeParams, n: int, env: Env) -> None:
        self.env, self.n = env, n
        try:
            self.transport = open_transport(params.transport_settings(n))
        except (LinkError, OSError) as exc:
            raise Failed(f"cannot open the board link: {exc}") from exc
        self.flags: int | None = None
        self.rpm_max: list[float] = [0.0] * n
        self._next_hb = -math.inf

    def close(self) -> None:
        self.transport.close()

    def poll(self, timeout: float) -> None:
        """Heartbeat when due, then read for up to ``timeout`` s."""
        now = self.env.clock()
        if now >= self._next_hb:
            self.transport.send(Heartbeat(ROLE_BRIDGE, 0))
            self._next_hb = now + 0.25
        for m in self.transport.receive(timeout):
            if isinstance(m, Heartbeat) and m.role == ROLE_BOARD or isinstance(m, BoardStatus):
                self.flags = m.flags
            elif isinstance(m, EscTelemetry):
                self.rpm_max = [max(a, float(b)) for a, b in zip(self.rpm_max, m.rpm,
                                                                  strict=False)]

    def listen(self, wait: float) -> int | None:
        """The board's flags heard within ``wait`` s (None: no board answered)."""
        end = self.env.clock() + wait
        while self.flags is None and self.env.clock() < end:
            self.poll(0.05)
        return self.flags

    def send(self, commands: Sequence[float]) -> None:
        self.transport.send(MotorCommand(tuple(float(c) for c in commands)))


# --- shared steps -----------------------------------------------------------------------------

def check_disarmed(args: argparse.Namespace, env: Env, ctx: Context,
                   link: BoardLink | None = None) -> BoardLink | None:
    """Refused while the flight controller is armed (ROS) or the link board reports its ESCs
    armed. ``link``: an open board link to ask (else one is opened for ``--link-wait`` s and
    closed; no board answering is noted, not refused)."""
    if env.armed_query is not None:
        armed = env.armed_query(args.ros_wait)
        if armed:
            raise Refused("the flight controller is armed (flight_controller/armed): disarm "
                          "first")
        env.out("flight_controller/armed: " + ("not armed" if armed is False
                                               else "no answer (no flight controller running)"))
    else:
        env.out("flight_controller/armed: not checked (no ROS)")
    own = link is None
    if own:
        try:
            link = BoardLink(ctx.bridge, ctx.config.robot.n_links, env)
        except Failed as exc:
            env.out(f"link board: not checked ({exc})")
            return None
    assert link is not None
    try:
        flags = link.listen(args.link_wait)
    finally:
        if own:
            link.close()
    if flags is None:
        env.out(f"link board: no answer within {args.link_wait:g} s: not checked")
    elif flags & FLAG_ESC_ARMED:
        raise Refused("the link board reports its ESCs armed (someone is commanding the "
                      "motors): stop the bridge first")
    else:
        env.out("link board: ESCs not armed")
    return None if own else link


def confirm(env: Env, prompt: str, word: str) -> None:
    """The user must type ``word``; anything else (or end of input) is Refused."""
    try:
        answer = env.ask(f"{prompt} Type '{word}' to go on: ")
    except EOFError:
        answer = ""
    if answer.strip() != word:
        raise Refused("not confirmed")


@dataclass
class Context:
    """The loaded settings: config, servo bus (``--port`` / ``--baud`` applied), bridge."""

    config: Config
    dxl: DynamixelParams
    bridge: BridgeParams


def context(args: argparse.Namespace) -> Context:
    config = load_config(args.config)
    dxl = DynamixelParams.from_values(config.robot, config.node_params(DYNAMIXEL_SECTION))
    changes: dict[str, Any] = {}
    if getattr(args, "port", None):
        changes["port"] = args.port
    if getattr(args, "baud", None):
        changes["baud"] = args.baud
    dxl = replace(dxl, **changes)
    bridge = BridgeParams.from_values(config.robot, config.node_params(BRIDGE_SECTION))
    if getattr(args, "transport", None):
        bridge = replace(bridge, transport=args.transport)
    if getattr(args, "link", None):
        key = "serial_port" if uses_serial_link(bridge.transport) else "mavlink_url"
        bridge = replace(bridge, **{key: args.link})
    return Context(config, dxl, bridge)


def _model_name(number: int) -> str:
    return next((t.model for t in CONTROL_TABLES.values() if t.model_number == number),
                f"model {number}")


# --- subcommands ------------------------------------------------------------------------------

def cmd_scan(args: argparse.Namespace, env: Env, ctx: Context) -> int:
    bauds = sorted(BAUD_RATES.values()) if args.all_bauds else [ctx.dxl.baud]
    found = 0
    port = ServoPort(ctx.dxl.port, bauds[0])
    try:
        for baud in bauds:
            if len(bauds) > 1:
                try:
                    port.set_baud(baud)
                except Failed as exc:  # an adapter without that rate: the others are tried
                    env.out(f"{baud} baud skipped: {exc}")
                    continue
            for dxl_id, (model, firmware) in sorted(port.broadcast().items()):
                env.out(f"id {dxl_id}: {_model_name(model)} (model number {model}), firmware "
                        f"{firmware}, {baud} baud")
                found += 1
    finally:
        port.close()
    env.out(f"{found} servo(s) on {ctx.dxl.port}")
    return EXIT_OK if found else EXIT_FAILED


def _eeprom_servo(port: ServoPort, dxl_id: int) -> Any:
    table = port.table(dxl_id)
    if port.read(dxl_id, "torque_enable", table):
        raise Refused(f"servo id {dxl_id} has torque on: EEPROM writes need torque off")
    return table


def cmd_set_id(args: argparse.Namespace, env: Env, ctx: Context) -> int:
    if not 0 <= args.new <= 252:
        raise Refused(f"id {args.new} is not in 0..252")
    check_disarmed(args, env, ctx)
    port = ServoPort(ctx.dxl.port, ctx.dxl.baud)
    try:
        table = _eeprom_servo(port, args.old)
        if port.ping(args.new) is not None:
            raise Refused(f"id {args.new} is taken on the bus")
        confirm(env, f"Servo id {args.old} ({table.model}) becomes id {args.new}.", "yes")
        port.write(args.old, "id", args.new, table)
        if port.ping(args.new) is None:
            raise Failed(f"no answer at the new id {args.new}")
    finally:
        port.close()
    env.out(f"servo id {args.old} is now id {args.new}")
    return EXIT_OK


def cmd_set_baud(args: argparse.Namespace, env: Env, ctx: Context) -> int:
    reg = next((k for k, v in BAUD_RATES.items() if v == args.rate), None)
    if reg is None:
        raise Refused(f"baud {args.rate} is not one of {sorted(BAUD_RATES.values())}")
    check_disarmed(args, env, ctx)
    port = ServoPort(ctx.dxl.port, ctx.dxl.baud)
    try:
        table = _eeprom_servo(port, args.id)
        confirm(env, f"Servo id {args.id} ({table.model}) goes from {ctx.dxl.baud} to "
                     f"{args.rate} baud.", "yes")
        port.write(args.id, "baud_rate", reg, table)
        port.set_baud(args.rate)
        if port.ping(args.id) is None:
            raise Failed(f"servo id {args.id} does not answer at {args.rate} baud")
    finally:
        port.close()
    env.out(f"servo id {args.id} is now at {args.rate} baud")
    return EXIT_OK


def known_form(ctx: Context, args: argparse.Namespace) -> np.ndarray:
    n = ctx.config.robot.n_links
    if args.angles:
        q = np.array([float(v) for v in args.angles.split(",")])
    else:
        from halo_ros.planning.planner import key_forms

        forms = dict(key_forms(ctx.config))
        if args.form not in forms:
            raise Refused(f"no key form {args.form!r} (have: {', '.join(forms)})")
        q = np.asarray(forms[args.form], dtype=float)
    if q.shape != (n,):
        raise Refused(f"need {n} joint angles, got {q.size}")
    return q


def offsets_for(q: Sequence[float], ticks: Sequence[int], signs: Sequence[int]) -> list[float]:
    """Offsets (rad, in [-pi, pi)) so that servo position ``ticks`` reads joint angle ``q``:
    ``q = offset + sign (ticks - 2048) 2 pi / 4096``."""
    out = []
    for qj, t, s in zip(q, ticks, signs, strict=True):
        off = qj - s * (t - POSITION_CENTRE) * POSITION_UNIT
        out.append(float((off + math.pi) % (2 * math.pi) - math.pi))
    return out


def cmd_calibrate(args: argparse.Namespace, env: Env, ctx: Context) -> int:
    q = known_form(ctx, args)
    port = ServoPort(ctx.dxl.port, ctx.dxl.baud)
    try:
        ticks = []
        for dxl_id in ctx.dxl.ids:
            table = port.table(dxl_id)
            ticks.append(port.read(dxl_id, "present_position", table))
    finally:
        port.close()
    offsets = offsets_for(q, ticks, ctx.dxl.signs)
    for j, (dxl_id, t, off) in enumerate(zip(ctx.dxl.ids, ticks, offsets, strict=True)):
        env.out(f"joint {j + 1} (id {dxl_id}): position {t} ticks, joint {q[j]:+.4f} rad, "
                f"offset {off:+.4f} rad")
    target = Path(args.write) if args.write else ctx.config.path and Path(ctx.config.path)
    if not target:
        raise Refused("no config file to write: give --write FILE")
    form = args.form if not args.angles else "given angles"
    write_values(Path(target), DYNAMIXEL_SECTION, {"offsets": [round(o, 6) for o in offsets]},
                 f"halo_hw calibrate: the ring held in {form}", env)
    return EXIT_OK


def cmd_move(args: argparse.Namespace, env: Env, ctx: Context) -> int:
    robot, dxl = ctx.config.robot, ctx.dxl
    if not 1 <= args.joint <= len(dxl.ids):
        raise Refused(f"no joint {args.joint} (1..{len(dxl.ids)})")
    if not robot.joint_min <= args.angle <= robot.joint_max:
        raise Refused(f"{args.angle:g} rad is outside joint {args.joint}'s limits "
                      f"[{robot.joint_min:.4f}, {robot.joint_max:.4f}] rad")
    speed = min(args.speed, robot.servo_speed)
    if speed <= 0:
        raise Refused("--speed must be > 0")
    check_disarmed(args, env, ctx)
    j = args.joint - 1
    dxl_id, off, sign = dxl.ids[j], dxl.offsets[j], dxl.signs[j]
    port = ServoPort(dxl.port, dxl.baud)
    try:
        table = port.table(dxl_id)
        if port.read(dxl_id, "operating_mode", table) != POSITION_MODE:
            raise Refused(f"servo id {dxl_id} is not in position control mode")
        present = port.read(dxl_id, "present_position", table)
        port.write(dxl_id, "profile_velocity", speed_to_units(speed), table)
        if not port.read(dxl_id, "torque_enable", table):
            port.write(dxl_id, "goal_position", present, table)  # no jump at torque on
            port.write(dxl_id, "torque_enable", 1, table)
        port.write(dxl_id, "goal_position", joint_to_ticks(args.angle, off, sign), table)
        q0 = ticks_to_joint(present, off, sign)
        end = env.clock() + abs(args.angle - q0) / speed + args.timeout
        q = q0
        while env.clock() < end:
            q = ticks_to_joint(port.read(dxl_id, "present_position", table), off, sign)
            if abs(q - args.angle) <= MOVE_TOLERANCE:
                break
            env.sleep(0.05)
    finally:
        port.close()
    env.out(f"joint {args.joint} (id {dxl_id}): {q0:+.4f} -> {q:+.4f} rad (target "
            f"{args.angle:+.4f}, {speed:g} rad/s); torque left on")
    if abs(q - args.angle) > MOVE_TOLERANCE:
        raise Failed(f"joint {args.joint} did not reach {args.angle:+.4f} rad (at {q:+.4f})")
    return EXIT_OK


def cmd_spin(args: argparse.Namespace, env: Env, ctx: Context) -> int:
    n = ctx.config.robot.n_links
    if not 1 <= args.esc <= n:
        raise Refused(f"no ESC {args.esc} (1..{n})")
    if not 0.0 <= args.fraction <= 1.0:
        raise Refused(f"fraction {args.fraction:g} is not in [0, 1]")
    if not 0.0 < args.seconds <= SPIN_MAX:
        raise Refused(f"--seconds must be in (0, {SPIN_MAX:g}]")
    link = BoardLink(ctx.bridge, n, env)
    try:
        if link.listen(args.link_wait) is None:
            raise Failed(f"no link board answers on {link.transport.describe()}")
        check_disarmed(args, env, ctx, link)
        confirm(env, f"PROPELLERS OFF? ESC {args.esc} spins at {args.fraction:g} for "
                     f"{args.seconds:g} s.", "spin")
        safe = [ctx.bridge.safe_command] * n
        period = 1.0 / SPIN_RATE
        end = env.clock() + args.arm_timeout
        while not (link.flags or 0) & FLAG_ESC_ARMED:  # the ESCs arm on a run of safe commands
            if env.clock() > end:
                raise Failed(f"the ESCs did not arm within {args.arm_timeout:g} s of safe "
                             f"commands")
            link.send(safe)
            link.poll(period)
        cmds = list(safe)
        cmds[args.esc - 1] = args.fraction
        t0 = env.clock()
        while env.clock() - t0 < args.seconds:
            link.send(cmds)
            link.poll(period)
        for _ in range(int(0.3 * SPIN_RATE)):
            link.send(safe)
            link.poll(period)
        rpm = link.rpm_max[args.esc - 1]
    finally:
        link.close()
    env.out(f"ESC {args.esc}: {args.fraction:g} for {args.seconds:g} s, then safe; max "
            f"telemetry {rpm:.0f} rpm")
    return EXIT_OK


def fit_thrust_curve(rows: Sequence[tuple[float, float]]) -> tuple[tuple[float, float, float],
                                                                    float]:
    """Least-squares T(u) = c0 + c1 u + c2 u^2 through (command, thrust N) ``rows``:
    (coefficients, rms residual N). ConfigError when the curve does not increase on [0, 1]."""
    u = np.array([r[0] for r in rows], dtype=float)
    t = np.array([r[1] for r in rows], dtype=float)
    a = np.stack([np.ones_like(u), u, u * u], axis=1)
    coef, *_ = np.linalg.lstsq(a, t, rcond=None)
    c = (float(coef[0]), float(coef[1]), float(coef[2]))
    ThrustCurve(c)
    rms = float(np.sqrt(np.mean((a @ coef - t) ** 2)))
    return c, rms


def read_csv(path: Path) -> list[tuple[float, float]]:
    """Rows (command 0..1, thrust N) of a CSV; a header line and blank lines are skipped."""
    rows = []
    with open(path, newline="") as f:
        for k, rec in enumerate(csv.reader(f)):
            if not rec or not "".join(rec).strip():
                continue
            try:
                u, thrust = float(rec[0]), float(rec[1])
            except (ValueError, IndexError):
                if k == 0:
                    continue  # the header
                raise Refused(f"{path}:{k + 1}: need 'command, thrust' numbers, got "
                              f"{rec!r}") from None
            if not (0.0 <= u <= 1.0 and math.isfinite(thrust)):
                raise Refused(f"{path}:{k + 1}: command {u:g} not in [0, 1] or thrust not "
                              f"finite")
            rows.append((u, thrust))
    return rows


def cmd_fit(args: argparse.Namespace, env: Env, ctx: Context) -> int:
    rows = read_csv(Path(args.csv))
    if len({u for u, _ in rows}) < 3:
        raise Refused(f"{args.csv}: need at least 3 different commands, got {len(rows)} rows")
    try:
        coeffs, rms = fit_thrust_curve(rows)
    except ConfigError as exc:
        raise Failed(f"the fit does not give a usable curve: {exc}") from exc
    env.out(f"thrust_curve: [{coeffs[0]:.6g}, {coeffs[1]:.6g}, {coeffs[2]:.6g}] N (rms "
            f"residual {rms:.4g} N over {len(rows)} points; T(1) = {sum(coeffs):.4g} N)")
    if args.write:
        write_values(Path(args.write), BRIDGE_SECTION,
                     {"thrust_curve": [round(c, 6) for c in coeffs]},
                     f"halo_hw fit of {Path(args.csv).name} ({len(rows)} points, rms "
                     f"{rms:.3g} N)", env)
    return EXIT_OK


# --- the parser -------------------------------------------------------------------------------

EXITS = ("Exit codes: 0 done, 1 failed (no answer, write/verification failed, bad fit), "
         "2 usage or config error, 3 refused (armed, not confirmed, outside the limits)")


def parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    ap = argparse.ArgumentParser(
        prog="halo_hw", formatter_class=fmt, epilog=EXITS,
        description=__doc__.split("\n\nExit codes")[0].replace("``", "")
        + "\n\nInput: the config file and the hardware (a Dynamixel bus, the link board); "
        "Output: one line per result on stdout, config edits in place (calibrate, fit).")
    sub = ap.add_subparsers(dest="command", required=True)

    def add(name: str, help_: str, description: str, fn: Callable[..., int], bus: bool = True,
            moves: bool = False) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_, description=description, epilog=EXITS,
                           formatter_class=fmt)
        p.set_defaults(fn=fn)
        p.add_argument("--config", default=None,
                       help="halo.yaml to read (default: the installed one)")
        if bus:
            p.add_argument("--port", default=None,
                           help="servo bus device (default: dynamixel.port of the config)")
            p.add_argument("--baud", type=int, default=None, choices=sorted(BAUD_RATES.values()),
                           help="bus baud rate (default: dynamixel.baud)")
        if moves:
            p.add_argument("--ros-wait", type=float, default=1.0,
                           help="s to wait for flight_controller/armed (default 1)")
            p.add_argument("--link-wait", type=float, default=1.5,
                           help="s to wait for a link board heartbeat (default 1.5)")
            p.add_argument("--link", default=None,
                           help="board link: mavlink URL or serial device (default: the "
                                "hardware_bridge section's)")
            p.add_argument("--transport", default=None, choices=PROTOCOLS,
                           help="board protocol (default: hardware_bridge.transport)")
        return p

    p = add("scan", "list the servos on the bus",
            "Broadcast-ping the Dynamixel bus. Input: the bus (--port, --baud or --all-bauds).\n"
            "Output: one line per servo: 'id N: MODEL (model number M), firmware F, B baud',\n"
            "then 'K servo(s) on PORT'. Exit 1 when no servo answers.", cmd_scan)
    p.add_argument("--all-bauds", action="store_true", help="try every baud rate in turn")
    p = add("set-id", "change a servo's id (EEPROM)",
            "Write a servo's ID (register 7). Input: OLD and NEW ids; the servo must answer at\n"
            "OLD with torque off, NEW must be free; refused while armed; asks you to type\n"
            "'yes'. Output: 'servo id OLD is now id NEW' after a ping at NEW.", cmd_set_id,
            moves=True)
    p.add_argument("old", type=int, help="the servo's id now")
    p.add_argument("new", type=int, help="its new id (0..252, free on the bus)")
    p = add("set-baud", "change a servo's baud rate (EEPROM)",
            "Write a servo's Baud Rate (register 8). Input: ID and BAUD (bit/s); torque off;\n"
            "refused while armed; asks you to type 'yes'. Output: 'servo id N is now at B\n"
            "baud' after a ping at the new rate (set dynamixel.baud to match).", cmd_set_baud,
            moves=True)
    p.add_argument("id", type=int, help="the servo's id")
    p.add_argument("rate", type=int, help=f"new baud rate, one of {sorted(BAUD_RATES.values())}")
    p = add("calibrate", "joint offsets from a known form",
            "Hold the ring in a known form (a key form of the config, or the joint angles in\n"
            "rad), read every configured servo's position and compute each joint's offset so\n"
            "that it reads that form: offset = q - sign (ticks - 2048) 2pi/4096, in [-pi, pi).\n"
            "Output: one line per joint; dynamixel.offsets written to --write FILE (default:\n"
            "--config), other lines and comments of the file kept.", cmd_calibrate)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--form", help="a key form name of the config (e.g. octagon)")
    g.add_argument("--angles", help="the joint angles, rad, comma separated")
    p.add_argument("--write", default=None, help="config file to write (default: --config)")
    p = add("move", "move one joint slowly",
            "Move one joint to ANGLE (rad, the joint frame: the configured offset and sign)\n"
            "at --speed rad/s (Profile Velocity), within the robot's joint limits; torque is\n"
            "enabled at the present position first (no jump) and left on. Refused while\n"
            "armed. Output: 'joint J (id N): Q0 -> Q rad (target ...)'. Exit 1 when the\n"
            "joint does not get within 0.02 rad in time.", cmd_move, moves=True)
    p.add_argument("joint", type=int, help="joint number, 1-based")
    p.add_argument("angle", type=float, help="target joint angle, rad")
    p.add_argument("--speed", type=float, default=0.2,
                   help="rad/s (default 0.2; at most the robot's servo_speed)")
    p.add_argument("--timeout", type=float, default=3.0,
                   help="s allowed beyond the move's own time (default 3)")
    p = add("spin", "spin one ESC (propellers off)",
            "Spin ESC (1-based) at FRACTION of full command for --seconds (at most 3) through\n"
            "the link board (the hardware_bridge link): safe commands until the ESCs arm,\n"
            f"FRACTION at {SPIN_RATE:g} Hz, then safe commands; if this stops, the board's\n"
            "watchdog stops the motor. Refused while armed; asks you to type 'spin' (remove\n"
            "the propellers first). Output: the command, duration and the max telemetry rpm.",
            cmd_spin, bus=False, moves=True)
    p.add_argument("esc", type=int, help="ESC number, 1-based")
    p.add_argument("fraction", type=float, help="command fraction 0..1")
    p.add_argument("--seconds", type=float, default=1.0, help=f"0 < s <= {SPIN_MAX:g}")
    p.add_argument("--arm-timeout", type=float, default=2.0,
                   help="s of safe commands allowed for the ESCs to arm (default 2)")
    p = add("fit", "fit the thrust curve to load-cell data",
            "Fit T(u) = c0 + c1 u + c2 u^2 (least squares) to a CSV of 'command, thrust'\n"
            "rows (command 0..1, thrust N from a load cell; one header line allowed). The\n"
            "curve must increase on [0, 1]. Output: 'thrust_curve: [c0, c1, c2] N (rms\n"
            "residual ...)'; with --write FILE, hardware_bridge.thrust_curve is set in it.",
            cmd_fit, bus=False)
    p.add_argument("csv", help="CSV file: command, thrust (N)")
    p.add_argument("--write", default=None, help="config file to write the curve to")
    return ap


def main(argv: list[str] | None = None, env: Env | None = None) -> int:
    """Entry point without ROS (``armed_query`` in ``env`` when ROS is available)."""
    env = env or Env()
    ap = parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0) and EXIT_USAGE
    try:
        ctx = context(args)
        return args.fn(args, env, ctx)
    except ConfigError as exc:
        print(f"halo_hw: config error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except Refused as exc:
        print(f"halo_hw {args.command}: refused: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except Failed as exc:
        print(f"halo_hw {args.command}: failed: {exc}", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
