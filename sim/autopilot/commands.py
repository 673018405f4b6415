"""MAVLink command dispatch of a simulated autopilot: COMMAND_LONG / COMMAND_INT and SET_MODE
carried out on the autopilot and answered with COMMAND_ACK (and the message asked for).

Runs on the simulator's real-time thread (``World.poll_io`` dispatches incoming MAVLink between
physics ticks). Reaches the autopilot only through :class:`CommandTarget`; it does not import
:mod:`sim.autopilot.base`, which imports it.
"""

from __future__ import annotations

from typing import Protocol

from pymavlink.dialects.v20 import common as mav

from sim.autopilot.arming import FORCE_MAGIC
from sim.autopilot.setpoints import finite
from sim.autopilot.telemetry import TelemetrySchedule

SEV_CRITICAL = mav.MAV_SEVERITY_CRITICAL
SEV_WARNING = mav.MAV_SEVERITY_WARNING

#: the commands ``refuse.silent`` leaves unanswered: the ones that change what the vehicle does
SILENCED = frozenset(
    {
        mav.MAV_CMD_COMPONENT_ARM_DISARM,
        mav.MAV_CMD_DO_SET_MODE,
        mav.MAV_CMD_NAV_TAKEOFF,
        mav.MAV_CMD_NAV_LAND,
        mav.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    }
)
#: MAVLink messages the autopilot acts on, and the method that handles each; every other
#: well-formed message is counted as ``unhandled`` (a name-built dispatch would let a message
#: type reach any method whose name happens to match)
HANDLERS = {
    "SET_ATTITUDE_TARGET": "on_set_attitude_target",
    "SET_POSITION_TARGET_LOCAL_NED": "on_set_position_target_local_ned",
    "VISION_POSITION_ESTIMATE": "on_vision_position_estimate",
    "ODOMETRY": "on_odometry",
    "SET_MODE": "on_set_mode",
    "COMMAND_LONG": "on_command_long",
    "COMMAND_INT": "on_command_int",
    "PARAM_REQUEST_LIST": "on_param_request_list",
    "PARAM_REQUEST_READ": "on_param_request_read",
    "PARAM_SET": "on_param_set",
}


class CommandTarget(Protocol):
    """What a command acts on: the autopilot's arming, modes, messages and test hooks."""

    counters: dict[str, int]
    refuse: dict[str, bool]
    unsupported_commands: dict[int, int]
    armed: bool
    MODES: dict
    LAND_MODE: str
    ARM_PREFIX: str
    telemetry: TelemetrySchedule
    t_s: float

    def send(self, msg) -> None: ...
    def statustext(self, severity: int, text: str) -> None: ...
    def arm(self, force: bool = False) -> tuple[bool, str | None]: ...
    def disarm(self, reason: str, force: bool = False) -> tuple[bool, str | None]: ...
    def set_mode(self, mode: str, source: str = "command") -> tuple[bool, str | None]: ...
    def on_takeoff_command(self, param7: float) -> tuple[int, str | None]: ...
    def decode_mode(self, base_mode: float, main: float, sub: float) -> str | None: ...
    def split_custom_mode(self, base_mode: int, custom_mode: int) -> tuple[float, float, float]: ...
    def resolve_mode_name(self, name: str) -> str | None: ...
    def message_by_id(self, msg_id: int): ...
    def msg_autopilot_version(self): ...
    def send_home_position(self) -> None: ...


def ack(ap: CommandTarget, command: int, result: int, requester: tuple[int, int] = (0, 0)) -> None:
    """COMMAND_ACK to ``requester`` (system, component); refusals are counted."""
    if result == mav.MAV_RESULT_DENIED or result == mav.MAV_RESULT_TEMPORARILY_REJECTED:
        ap.counters["commands_denied"] += 1
    elif result == mav.MAV_RESULT_UNSUPPORTED:
        ap.counters["commands_unsupported"] += 1
    ap.send(mav.MAVLink_command_ack_message(command, result, 0, 0, requester[0], requester[1]))


def _arm_disarm(ap: CommandTarget, cmd: int, p: list, who: tuple[int, int]) -> None:
    force = finite(p[1]) and round(p[1]) == FORCE_MAGIC
    if not finite(p[0]) or p[0] not in (0.0, 1.0):
        ap.counters["bad_fields"] += 1
        ap.statustext(SEV_WARNING, f"Arm/disarm: invalid param1 {p[0]}"[:50])
        return ack(ap, cmd, mav.MAV_RESULT_DENIED, who)
    if p[0] == 1.0:
        ok, why = (False, "refused (test hook)") if ap.refuse["arm"] else ap.arm(force)
        if not ok:
            ap.statustext(SEV_CRITICAL, f"{ap.ARM_PREFIX}: {why}"[:50])
    else:
        ok, why = ap.disarm("by external command", force)
        if not ok:
            ap.statustext(SEV_CRITICAL, f"Disarming denied: {why}"[:50])
    return ack(ap, cmd, mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_DENIED, who)


def _to_mode(ap: CommandTarget, cmd: int, mode: str, source: str, what: str, who) -> None:
    ok, why = ap.set_mode(mode, source)
    if not ok:
        ap.statustext(SEV_CRITICAL, f"{what} denied: {why}"[:50])
    return ack(ap, cmd, mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_DENIED, who)


def on_command(ap: CommandTarget, cmd: int, p: list, who: tuple[int, int]) -> None:
    """One COMMAND_LONG/INT: ``p`` its seven params, ``who`` (system, component) to answer."""
    ap.counters["commands"] += 1
    c = mav
    if cmd == c.MAV_CMD_COMPONENT_ARM_DISARM and finite(p[0]) and p[0] == 1.0:
        ap.counters["arm_requests"] += 1
    if cmd == c.MAV_CMD_DO_SET_MODE:
        ap.counters["mode_requests"] += 1
    if ap.refuse["silent"] and cmd in SILENCED:
        ap.counters["commands_unanswered"] += 1
        return None
    if cmd == c.MAV_CMD_COMPONENT_ARM_DISARM:
        return _arm_disarm(ap, cmd, p, who)
    if cmd == c.MAV_CMD_DO_SET_MODE:
        return do_set_mode(ap, cmd, p[0], p[1], p[2], who)
    if cmd == c.MAV_CMD_NAV_TAKEOFF:
        result, why = ap.on_takeoff_command(p[6])
        if why:
            ap.statustext(SEV_CRITICAL, f"Takeoff denied: {why}"[:50])
        return ack(ap, cmd, result, who)
    if cmd == c.MAV_CMD_NAV_LAND:
        return _to_mode(ap, cmd, ap.LAND_MODE, "land command", "Land", who)
    if cmd == c.MAV_CMD_NAV_RETURN_TO_LAUNCH and "RTL" in ap.MODES:
        return _to_mode(ap, cmd, "RTL", "return command", "Return", who)
    if cmd == c.MAV_CMD_DO_FLIGHTTERMINATION:
        if finite(p[0]) and p[0] >= 0.5:
            ap.armed = False
            ap.statustext(SEV_CRITICAL, "Flight termination: motors off")
        return ack(ap, cmd, c.MAV_RESULT_ACCEPTED, who)
    if cmd == c.MAV_CMD_SET_MESSAGE_INTERVAL:
        if ap.refuse["intervals"]:
            return ack(ap, cmd, c.MAV_RESULT_DENIED, who)
        if not finite(p[0], p[1]):
            return ack(ap, cmd, c.MAV_RESULT_UNSUPPORTED, who)
        return ack(ap, cmd, ap.telemetry.set_interval(int(p[0]), p[1], ap.t_s), who)
    if cmd == c.MAV_CMD_GET_MESSAGE_INTERVAL:
        iv_us = ap.telemetry.interval_us(int(p[0])) if finite(p[0]) else None
        if iv_us is None:
            return ack(ap, cmd, c.MAV_RESULT_UNSUPPORTED, who)
        ack(ap, cmd, c.MAV_RESULT_ACCEPTED, who)
        return ap.send(mav.MAVLink_message_interval_message(int(p[0]), iv_us))
    if cmd == c.MAV_CMD_REQUEST_MESSAGE:
        msg = ap.message_by_id(int(p[0])) if finite(p[0]) and 0 <= p[0] < 2**24 else None
        if msg is None:
            return ack(ap, cmd, c.MAV_RESULT_UNSUPPORTED, who)
        ack(ap, cmd, c.MAV_RESULT_ACCEPTED, who)
        return ap.send(msg)
    if cmd == c.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        ack(ap, cmd, c.MAV_RESULT_ACCEPTED, who)
        return ap.send(ap.msg_autopilot_version())
    if cmd == c.MAV_CMD_GET_HOME_POSITION:
        ack(ap, cmd, c.MAV_RESULT_ACCEPTED, who)
        return ap.send_home_position()
    ap.unsupported_commands[cmd] = ap.unsupported_commands.get(cmd, 0) + 1
    return ack(ap, cmd, c.MAV_RESULT_UNSUPPORTED, who)


def on_set_mode_message(ap: CommandTarget, m) -> None:
    """SET_MODE (the message): as DO_SET_MODE, unacknowledged."""
    ap.counters["mode_requests"] += 1
    if ap.refuse["silent"]:
        ap.counters["commands_unanswered"] += 1
        return
    base, main, sub = ap.split_custom_mode(m.base_mode, m.custom_mode)
    do_set_mode(ap, mav.MAV_CMD_DO_SET_MODE, base, main, sub, (0, 0), send_ack=False)


def do_set_mode(
    ap: CommandTarget, cmd: int, base: float, main: float, sub: float, who, send_ack: bool = True
) -> None:
    """DO_SET_MODE's (base mode, custom main, custom sub) decoded by the flavour and entered."""
    if not finite(base, main) or (sub is not None and not finite(sub)):
        ap.counters["bad_fields"] += 1
        if send_ack:
            ack(ap, cmd, mav.MAV_RESULT_DENIED, who)
        return
    name = None
    if int(base) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        name = ap.decode_mode(base, main, sub)
    if name is None:
        ap.counters["bad_fields"] += 1
        ap.statustext(SEV_WARNING, f"Unsupported mode {base:g}/{main:g}/{sub:g}"[:50])
        if send_ack:
            ack(ap, cmd, mav.MAV_RESULT_UNSUPPORTED, who)
        return
    if ap.refuse["offboard"] and name in (ap.resolve_mode_name("OFFBOARD"), "GUIDED_NOGPS"):
        ok, why = False, "refused (test hook)"
    else:
        ok, why = ap.set_mode(name, "command")
    if not ok:
        ap.statustext(SEV_CRITICAL, f"Mode {name} denied: {why}"[:50])
    if send_ack:
        ack(ap, cmd, mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_DENIED, who)
