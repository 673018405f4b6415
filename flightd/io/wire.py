"""flightd's own messages on Zenoh: compact UTF-8 JSON with a schema version ``"v": 1``.

Pure encode/decode on the caller's thread: in the daemon the event loop (the state it publishes,
the commands) and, for the peers' states, whichever of the event loop and the planner's thread
applies the queued states (under the daemon's peer lock).

Two messages:

- :class:`VehicleState`, published by each daemon (>= 20 Hz) on ``flightd/<vehicle_id>/state``.
- :class:`Command`, sent by a ground station on ``flightd/<vehicle_id>/cmd`` or ``flightd/all/cmd``.

Decoding is strict, because these payloads come from the network: the payload must be at most
:data:`MAX_PAYLOAD_BYTES`, valid UTF-8, one JSON object without duplicate keys, with exactly the
fields of the schema (missing or unknown fields are errors), each of the right type (``true`` is
not an integer, ``1`` is accepted where a float is expected), every number finite (``NaN`` and
``Infinity`` are rejected), every integer within the range of a signed 64-bit integer (so that
other implementations read the same value), every string valid Unicode (a JSON escape of a lone
surrogate such as ``"\\ud800"`` is rejected). Names that end up in logs (a command's ``sender``,
a state's ``mission_state`` and ``flight_mode``) are at most :data:`MAX_NAME_CHARS` characters
without control characters. Every failure raises :class:`~flightd.errors.DecodeError` whose
message names the field. ``docs/input-validation.md`` lists every rule.

Key expressions (see :func:`mocap_key`, :func:`state_key`, :func:`command_key`,
:func:`alive_key`). Mocap body names: ``uav<sysid>`` for a vehicle (``sysid`` = MAVLink system id,
1-based), ``target`` for the ground target.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from flightd.compiled import use_compiled
from flightd.errors import DecodeError

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024
#: the longest ``sender``, ``mission_state`` or ``flight_mode`` accepted, characters
MAX_NAME_CHARS = 64
#: integers on the wire fit a signed 64-bit integer
MAX_INT = 2**63 - 1
#: formation slots index the vehicles of one fleet (MAVLink system ids 1..255)
MAX_FORMATION_SLOT = 254

#: Commands a ground station may send. ``start``: take off and run the mission; ``land``: land
#: where you are; ``hold``: stop following and hover; ``abort``: leave offboard, autopilot lands.
COMMANDS = frozenset({"start", "land", "hold", "abort"})

DEFAULT_PREFIX = "flightd"
DEFAULT_MOCAP_PREFIX = "mocap"
TARGET_BODY = "target"
ALL_VEHICLES = "all"

# ---------------------------------------------------------------------------------------------
# Key expressions


def _check_chunk(what: str, chunk: str) -> str:
    if not isinstance(chunk, str) or not chunk:
        raise ValueError(f"{what} must be a non-empty string, got {chunk!r}")
    bad = set(chunk) & set("/*$?#\x00 ")
    if bad:
        raise ValueError(f"{what} {chunk!r} contains characters not allowed in a key chunk: {sorted(bad)}")
    return chunk


def _check_prefix(prefix: str) -> str:
    for part in str(prefix).split("/"):
        _check_chunk("key prefix chunk", part)
    return prefix


def _check_vid(vehicle_id: int) -> int:
    if isinstance(vehicle_id, bool) or not isinstance(vehicle_id, int) or not 1 <= vehicle_id <= 255:
        raise ValueError(f"vehicle_id must be an int in 1..255 (MAVLink system id), got {vehicle_id!r}")
    return vehicle_id


def vehicle_body(sysid: int) -> str:
    """Mocap body name of the vehicle with MAVLink system id ``sysid`` (1-based): ``uav<sysid>``."""
    return f"uav{_check_vid(sysid)}"


def mocap_key(body: str, prefix: str = DEFAULT_MOCAP_PREFIX) -> str:
    """``<prefix>/<body>/pose``: where the mocap bridge publishes a body's CDR PoseStamped."""
    return f"{_check_prefix(prefix)}/{_check_chunk('body', body)}/pose"


def state_key(vehicle_id: int, prefix: str = DEFAULT_PREFIX) -> str:
    """``flightd/<vehicle_id>/state``: a daemon's :class:`VehicleState` stream."""
    return f"{_check_prefix(prefix)}/{_check_vid(vehicle_id)}/state"


def command_key(vehicle_id: int | str, prefix: str = DEFAULT_PREFIX) -> str:
    """``flightd/<vehicle_id>/cmd`` or, with ``"all"``, ``flightd/all/cmd``: :class:`Command` inbox."""
    if vehicle_id == ALL_VEHICLES:
        return f"{_check_prefix(prefix)}/{ALL_VEHICLES}/cmd"
    return f"{_check_prefix(prefix)}/{_check_vid(vehicle_id)}/cmd"  # type: ignore[arg-type]


def alive_key(vehicle_id: int, prefix: str = DEFAULT_PREFIX) -> str:
    """``flightd/<vehicle_id>/alive``: a daemon's liveliness token."""
    return f"{_check_prefix(prefix)}/{_check_vid(vehicle_id)}/alive"


def state_key_expr(prefix: str = DEFAULT_PREFIX) -> str:
    """Key expression matching every vehicle's state stream: ``flightd/*/state``."""
    return f"{_check_prefix(prefix)}/*/state"


def alive_key_expr(prefix: str = DEFAULT_PREFIX) -> str:
    """Key expression matching every vehicle's liveliness token: ``flightd/*/alive``."""
    return f"{_check_prefix(prefix)}/*/alive"


def vehicle_id_from_key(key: str, prefix: str = DEFAULT_PREFIX) -> int:
    """The vehicle id in ``<prefix>/<vid>/<leaf>``; raises DecodeError for any other key."""
    head = prefix + "/"
    if not key.startswith(head):
        raise DecodeError(f"key {key!r} does not start with {head!r}")
    parts = key[len(head) :].split("/")
    if len(parts) != 2 or not parts[0].isdigit() or not parts[0].isascii():
        raise DecodeError(f"key {key!r} is not {prefix}/<vehicle_id>/<leaf>")
    vid = int(parts[0])
    if not 1 <= vid <= 255:
        raise DecodeError(f"key {key!r}: vehicle id {vid} out of range 1..255")
    return vid


# ---------------------------------------------------------------------------------------------
# Messages


@dataclass(frozen=True, eq=False)
class VehicleState:
    """One vehicle's published state.

    Frames: ENU world, FLU body. ``stamp_s``: wall clock (``time.time()``), seconds.
    ``position_m``, ``velocity_m_s``: shape (3,), ENU. ``q``: shape (4,) ``[w, x, y, z]`` body→world.
    ``reference_m``: shape (3,) ENU position setpoint, or None. ``yaw_ref_rad``: ENU yaw setpoint
    (0 = east, CCW positive), or None. ``drops``: count of bad payloads per key/source.
    ``formation_slot``: the slot index on the formation circle, or None when unassigned.
    ``target_lost``: the target's mocap is stale (the vehicle holds, facing its last position).
    ``peers_active``: peer ids the planner forms the formation with; ``peers_avoided``: lost
    peers whose last known position is still kept at the safety distance. Both sorted.
    ``step_m``: shape (2,) ENU horizontal, the planner's chosen step h* of its newest fresh plan
    (``p_d = base + h*``, metres per planning step), or None when the vehicle follows no plan.
    These four are optional on the wire (absent: false, empty, null), so older senders still
    decode.
    """

    vehicle_id: int
    stamp_s: float
    mission_state: str
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    q: np.ndarray
    reference_m: np.ndarray | None = None
    yaw_ref_rad: float | None = None
    flight_mode: str = ""
    armed: bool = False
    in_air: bool = False
    healthy: bool = False
    last_error: str = ""
    drops: Mapping[str, int] = field(default_factory=dict)
    formation_slot: int | None = None
    target_lost: bool = False
    peers_active: tuple[int, ...] = ()
    peers_avoided: tuple[int, ...] = ()
    step_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name, n in (("position_m", 3), ("velocity_m_s", 3), ("q", 4)):
            object.__setattr__(self, name, _ro_array(getattr(self, name), n))
        if self.reference_m is not None:
            object.__setattr__(self, "reference_m", _ro_array(self.reference_m, 3))
        if self.step_m is not None:
            object.__setattr__(self, "step_m", _ro_array(self.step_m, 2))
        object.__setattr__(self, "drops", dict(self.drops))
        for name in ("peers_active", "peers_avoided"):
            object.__setattr__(self, name, tuple(sorted(int(v) for v in getattr(self, name))))


@dataclass(frozen=True)
class Command:
    """A ground-station command. ``command`` in :data:`COMMANDS`; ``seq``: sender's counter (>= 0),
    used to drop duplicates; ``stamp_s``: sender wall clock, seconds; ``sender``: free-form name."""

    command: str
    seq: int
    stamp_s: float
    sender: str


def _ro_array(v: Any, n: int) -> np.ndarray:
    a = np.array(v, dtype=float).reshape(n)
    a.setflags(write=False)
    return a


#: one encoder for every message (``json.dumps`` with arguments builds a new one per call)
_ENCODER = json.JSONEncoder(separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def _dumps(obj: dict) -> bytes:
    try:
        text = _ENCODER.encode(obj)
    except ValueError as e:
        raise ValueError(f"cannot encode {obj.get('type', 'message')}: non-finite number ({e})") from None
    return _checked_size(text)


def _vec(a: np.ndarray | None) -> list[float] | None:
    if a is None:
        return None
    if type(a) is np.ndarray and a.dtype == np.float64:
        return a.tolist()  # Python floats, in one call
    return [float(x) for x in a]


def encode_state(s: VehicleState) -> bytes:
    """Compact JSON bytes of ``s``; raises ValueError on non-finite numbers or oversize."""
    fast = _usual_state_json(
        s.vehicle_id,
        s.stamp_s,
        s.mission_state,
        _vec(s.position_m),
        _vec(s.velocity_m_s),
        _vec(s.q),
        _vec(s.reference_m),
        s.yaw_ref_rad,
        s.flight_mode,
        s.armed,
        s.in_air,
        s.healthy,
        s.last_error,
        s.drops,
        s.formation_slot,
        s.target_lost,
        s.peers_active,
        s.peers_avoided,
        _vec(s.step_m),
    )
    return _checked_size(fast) if fast is not None else _encode_state_message(s)


#: the state's JSON with every value in place, for :func:`_usual_state_json`
_STATE_JSON = (
    '{"v":%d,"vehicle_id":%s,"stamp_s":%s,"mission_state":%s,"position_m":[%s,%s,%s],'
    '"velocity_m_s":[%s,%s,%s],"q":[%s,%s,%s,%s],"reference_m":%s,"yaw_ref_rad":%s,'
    '"flight_mode":%s,"armed":%s,"in_air":%s,"healthy":%s,"last_error":%s,"drops":%s,'
    '"formation_slot":%s,"target_lost":%s,"peers_active":%s,"peers_avoided":%s,"step_m":%s}'
)
_json_str = json.encoder.encode_basestring  # what the encoder writes a str as (not ASCII-only)
_float_repr = float.__repr__  # what the encoder writes a finite float as
_int_repr = int.__repr__
_JSON_BOOL = {True: "true", False: "false"}


def _float_list(v: Any) -> str | None:
    """``[a,b,...]`` of a list of plain finite floats as the encoder writes it, else None."""
    for x in v:
        if type(x) is not float:
            return None
    if not math.isfinite(sum(v)):
        return None
    return "[" + ",".join(map(_float_repr, v)) + "]"


def _int_list(v: Any) -> str | None:
    for x in v:
        if type(x) is not int:
            return None
    return "[" + ",".join(map(_int_repr, v)) + "]"


def encode_state_values(
    vehicle_id: int,
    stamp_s: float,
    mission_state: str,
    position_m: Sequence[float],
    velocity_m_s: Sequence[float],
    q: Sequence[float],
    reference_m: Sequence[float] | None,
    yaw_ref_rad: float | None,
    flight_mode: str,
    armed: bool,
    in_air: bool,
    healthy: bool,
    last_error: str,
    drops: Mapping[str, int],
    formation_slot: int | None,
    target_lost: bool,
    peers_active: Sequence[int],
    peers_avoided: Sequence[int],
    step_m: Sequence[float] | None,
) -> bytes:
    """The bytes :func:`encode_state` makes of a :class:`VehicleState` of these values, from
    plain values (floats in lists or tuples, no arrays): what the state publisher sends.

    The usual state (plain finite floats, ``str`` texts, plain ints, three positions, four
    quaternion components, sorted peer ids) is formatted at once, byte for byte what the JSON
    encoder writes (a float as its ``repr``, a text escaped but not made ASCII); anything else
    is built into a :class:`VehicleState` (which checks the shapes) and goes through the encoder,
    with the same errors as :func:`encode_state`. Where the compiled encoder is built
    (:data:`STATE_ENCODER`), the usual state is written by it, byte for byte the same; what it
    does not take falls back to the Python (:func:`encode_state_values_py`)."""
    values = (  # VehicleState's field order
        vehicle_id, stamp_s, mission_state, position_m, velocity_m_s, q, reference_m, yaw_ref_rad,
        flight_mode, armed, in_air, healthy, last_error, drops, formation_slot, target_lost,
        peers_active, peers_avoided, step_m,
    )  # fmt: skip
    if _c_encode_state is not None:
        out = _c_encode_state(*values)  # the usual state's bytes, or None: the Python below
        if out is not None:
            return out
    return encode_state_values_py(*values)


def encode_state_values_py(*values: Any) -> bytes:
    """:func:`encode_state_values` of VehicleState's values in field order, in pure Python (the
    reference the compiled encoder is held to)."""
    fast = _usual_state_json(*values)
    return _checked_size(fast) if fast is not None else _encode_state_message(VehicleState(*values))


try:  # the usual state's bytes in C (setup.py builds it where a compiler is available)
    from flightd.io import _state_c
except ImportError:  # pragma: no cover - a build without the extension
    _state_c = None
#: set to 1 to encode the state in pure Python where the compiled encoder is built
PURE_STATE_ENV = "FLIGHTD_PURE_STATE"
#: the state encoder in use, ``"c"`` or ``"python"`` (chosen at import; the daemon logs it)
STATE_ENCODER = (
    "c"
    if use_compiled(
        "auto",
        _state_c is not None
        and (_state_c.SCHEMA_VERSION, _state_c.MAX_PAYLOAD_BYTES) == (SCHEMA_VERSION, MAX_PAYLOAD_BYTES),
        name="state encoder",
        what="state encoder (flightd/io/_state_c.c)",
        pure_env=PURE_STATE_ENV,
    )
    else "python"
)
_c_encode_state = _state_c.encode if STATE_ENCODER == "c" else None


def _checked_size(text: str) -> bytes:
    """``text`` as UTF-8; raises ValueError when it is more than a message may be."""
    data = text.encode("utf-8")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise ValueError(f"encoded message is {len(data)} bytes, more than {MAX_PAYLOAD_BYTES}")
    return data


def _encode_state_message(s: VehicleState) -> bytes:
    """``s`` through the JSON encoder (every value converted and checked)."""
    return _dumps(
        {
            "v": SCHEMA_VERSION,
            "vehicle_id": int(s.vehicle_id),
            "stamp_s": float(s.stamp_s),
            "mission_state": s.mission_state,
            "position_m": _vec(s.position_m),
            "velocity_m_s": _vec(s.velocity_m_s),
            "q": _vec(s.q),
            "reference_m": _vec(s.reference_m),
            "yaw_ref_rad": None if s.yaw_ref_rad is None else float(s.yaw_ref_rad),
            "flight_mode": s.flight_mode,
            "armed": bool(s.armed),
            "in_air": bool(s.in_air),
            "healthy": bool(s.healthy),
            "last_error": s.last_error,
            "drops": {str(k): int(v) for k, v in s.drops.items()},
            "formation_slot": None if s.formation_slot is None else int(s.formation_slot),
            "target_lost": bool(s.target_lost),
            "peers_active": list(s.peers_active),
            "peers_avoided": list(s.peers_avoided),
            "step_m": _vec(s.step_m),
        }
    )


def _usual_state_json(
    vehicle_id,
    stamp_s,
    mission_state,
    position_m,
    velocity_m_s,
    q,
    reference_m,
    yaw_ref_rad,
    flight_mode,
    armed,
    in_air,
    healthy,
    last_error,
    drops,
    formation_slot,
    target_lost,
    peers_active,
    peers_avoided,
    step_m,
) -> str | None:
    """The state's JSON text when every value is of the usual plain kind, else None."""
    if (
        type(vehicle_id) is not int
        or type(stamp_s) is not float
        or type(mission_state) is not str
        or type(flight_mode) is not str
        or type(last_error) is not str
        or type(armed) is not bool
        or type(in_air) is not bool
        or type(healthy) is not bool
        or type(target_lost) is not bool
        or len(position_m) != 3
        or len(velocity_m_s) != 3
        or len(q) != 4
    ):
        return None
    floats = (stamp_s, *position_m, *velocity_m_s, *q)
    for x in floats:
        if type(x) is not float:
            return None
    if not math.isfinite(sum(floats)):
        return None
    if reference_m is None:
        ref = "null"
    elif len(reference_m) != 3 or (ref := _float_list(reference_m)) is None:
        return None
    if yaw_ref_rad is None:
        yaw = "null"
    elif type(yaw_ref_rad) is not float or not math.isfinite(yaw_ref_rad):
        return None
    else:
        yaw = _float_repr(yaw_ref_rad)
    if step_m is None:
        step = "null"
    elif len(step_m) != 2 or (step := _float_list(step_m)) is None:
        return None
    if formation_slot is None:
        slot = "null"
    elif type(formation_slot) is not int:
        return None
    else:
        slot = _int_repr(formation_slot)
    if not drops:
        drops_json = "{}"
    else:
        parts = []
        for k, v in drops.items():
            if type(k) is not str or type(v) is not int:
                return None
            parts.append(_json_str(k) + ":" + _int_repr(v))
        drops_json = "{" + ",".join(parts) + "}"
    active = _int_list(peers_active)
    avoided = _int_list(peers_avoided)
    if active is None or avoided is None:
        return None
    if list(peers_active) != sorted(peers_active) or list(peers_avoided) != sorted(peers_avoided):
        return None  # the message sorts them
    b = _JSON_BOOL
    return _STATE_JSON % (
        SCHEMA_VERSION,
        _int_repr(vehicle_id),
        _float_repr(stamp_s),
        _json_str(mission_state),
        *map(_float_repr, position_m),
        *map(_float_repr, velocity_m_s),
        *map(_float_repr, q),
        ref,
        yaw,
        _json_str(flight_mode),
        b[armed],
        b[in_air],
        b[healthy],
        _json_str(last_error),
        drops_json,
        slot,
        b[target_lost],
        active,
        avoided,
        step,
    )


def encode_command(c: Command) -> bytes:
    """Compact JSON bytes of ``c``; raises ValueError for an unknown command or bad values."""
    if c.command not in COMMANDS:
        raise ValueError(f"unknown command {c.command!r}; known: {sorted(COMMANDS)}")
    if isinstance(c.seq, bool) or not isinstance(c.seq, int) or not 0 <= c.seq <= MAX_INT:
        raise ValueError(f"seq must be an int in 0..2**63-1, got {c.seq!r}")
    why = _name_problem(c.sender)
    if why:
        raise ValueError(f"sender {c.sender!r}: {why}")
    return _dumps(
        {
            "v": SCHEMA_VERSION,
            "command": c.command,
            "seq": c.seq,
            "stamp_s": float(c.stamp_s),
            "sender": c.sender,
        }
    )


# --- strict decoding ---------------------------------------------------------------------------


def _reject_constant(name: str) -> Any:
    raise DecodeError(f"non-finite number {name} is not allowed")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict:
    d = dict(pairs)
    if len(d) == len(pairs):
        return d
    seen: set = set()
    for k, _ in pairs:  # the first key that comes twice, as a key-by-key build would find it
        if k in seen:
            raise DecodeError(f"duplicate field {k!r}")
        seen.add(k)
    return d  # pragma: no cover - a shorter dict means a repeated key


#: one decoder for every payload (``json.loads`` with arguments builds a new one per call)
_DECODER = json.JSONDecoder(parse_constant=_reject_constant, object_pairs_hook=_no_duplicates)
#: the fields a message may have, per (required, optional) pair of :func:`_load`
_ALLOWED: dict[tuple[frozenset[str], frozenset[str]], frozenset[str]] = {}
_SCAN = _DECODER.scan_once


def _parse(text: str) -> Any:
    """``_DECODER.decode(text)``: the usual payload (a value from the first character to the
    last) in one scanner call; anything else (leading or trailing whitespace, extra data, any
    error) through ``decode`` itself, so it gets the same result or error."""
    try:
        obj, end = _SCAN(text, 0)
    except Exception:  # decode() below raises the error it should
        return _DECODER.decode(text)
    if end != len(text):
        return _DECODER.decode(text)
    return obj


def _load(
    what: str,
    payload: bytes | bytearray | memoryview,
    fields: frozenset[str],
    optional: frozenset[str] = frozenset(),
) -> dict:
    n = len(payload)
    if n > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"{what}: payload is {n} bytes, more than {MAX_PAYLOAD_BYTES}")
    try:
        text = bytes(payload).decode("utf-8")
    except UnicodeDecodeError as e:
        raise DecodeError(f"{what}: payload is not UTF-8 ({e.reason} at byte {e.start})") from None
    try:
        obj = _parse(text)
    except DecodeError as e:
        raise DecodeError(f"{what}: {e}") from None
    except (ValueError, RecursionError) as e:
        # ValueError also covers integers longer than Python's int-string digit limit
        raise DecodeError(f"{what}: payload is not valid JSON ({e})") from None
    if not isinstance(obj, dict):
        raise DecodeError(f"{what}: payload must be a JSON object, got {type(obj).__name__}")
    v = obj.get("v", None)
    if "v" not in obj:
        raise DecodeError(f"{what}: missing field 'v' (schema version)")
    if type(v) is not int or v != SCHEMA_VERSION:
        raise DecodeError(
            f"{what}: field 'v': unsupported schema version {_short(v)} (expected {SCHEMA_VERSION})"
        )
    keys = obj.keys()
    allowed = _ALLOWED.get((fields, optional))
    if allowed is None:
        allowed = _ALLOWED[(fields, optional)] = fields | optional | {"v"}
    if keys >= fields and keys <= allowed:
        return obj
    missing = sorted(fields - obj.keys())
    if missing:
        raise DecodeError(f"{what}: missing field(s) {missing}")
    unknown = sorted(obj.keys() - fields - optional - {"v"})
    if unknown:
        more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
        raise DecodeError(f"{what}: unknown field(s) {[k[:40] for k in unknown[:5]]}{more}")
    return obj


def _int(what: str, name: str, v: Any, lo: int = -MAX_INT - 1, hi: int = MAX_INT) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise DecodeError(f"{what}: field {name!r} must be an integer, got {_tname(v)}")
    if not lo <= v <= hi:
        raise DecodeError(f"{what}: field {name!r} = {_short(v)} out of range {lo}..{hi}")
    return v


def _float(what: str, name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise DecodeError(f"{what}: field {name!r} must be a number, got {_tname(v)}")
    try:
        f = float(v)
    except OverflowError:  # an integer literal beyond the float range (JSON allows 4300 digits)
        raise DecodeError(
            f"{what}: field {name!r} is not finite (an integer beyond the float range)"
        ) from None
    if not math.isfinite(f):
        raise DecodeError(f"{what}: field {name!r} is not finite")
    return f


def _str(what: str, name: str, v: Any) -> str:
    if not isinstance(v, str):
        raise DecodeError(f"{what}: field {name!r} must be a string, got {_tname(v)}")
    if not _is_unicode(v):
        raise DecodeError(f"{what}: field {name!r} is not valid Unicode (a lone surrogate escape)")
    return v


def _name(what: str, name: str, v: Any) -> str:
    s = _str(what, name, v)
    why = _name_problem(s)
    if why:
        raise DecodeError(f"{what}: field {name!r}: {why}")
    return s


def _is_unicode(s: str) -> bool:
    # json.loads turns "\ud800" into a lone surrogate, which no UTF-8 writer (log, file) accepts
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _name_problem(s: str) -> str:
    """Why ``s`` is not a name fit for a log line ("" when it is)."""
    if not isinstance(s, str):
        return f"must be a string, got {_tname(s)}"
    if len(s) > MAX_NAME_CHARS:
        return f"{len(s)} characters, more than {MAX_NAME_CHARS}"
    if not _is_unicode(s):
        return "not valid Unicode (a lone surrogate escape)"
    if s.isprintable():
        return ""
    bad = sorted({c for c in s if not c.isprintable()})
    if bad:
        return f"contains control or non-printable characters {bad!r}"
    return ""


def _bool(what: str, name: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise DecodeError(f"{what}: field {name!r} must be true/false, got {_tname(v)}")
    return v


def _floats(what: str, name: str, v: Any, n: int) -> list[float]:
    """``v`` checked to be a list of ``n`` finite numbers, as floats."""
    if not isinstance(v, list) or len(v) != n:
        raise DecodeError(f"{what}: field {name!r} must be a list of {n} numbers, got {_tname(v)}")
    # Fast path, the usual payload (plain finite floats); anything else takes the per-element
    # path, which names the bad element.
    if all(type(x) is float for x in v) and math.isfinite(sum(v)):
        return v
    return [_float(what, f"{name}[{i}]", x) for i, x in enumerate(v)]


def _short(v: Any, limit: int = 40) -> str:
    """``repr(v)`` cut to ``limit`` characters: error messages name hostile values, not copy them."""
    if isinstance(v, int) and not isinstance(v, bool) and v.bit_length() > 64:
        return f"a {v.bit_length()}-bit integer"
    r = repr(v)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def _tname(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, list):
        return f"list of {len(v)}"
    return type(v).__name__


_STATE_FIELDS = frozenset(
    {
        "vehicle_id",
        "stamp_s",
        "mission_state",
        "position_m",
        "velocity_m_s",
        "q",
        "reference_m",
        "yaw_ref_rad",
        "flight_mode",
        "armed",
        "in_air",
        "healthy",
        "last_error",
        "drops",
        "formation_slot",
    }
)
#: added after v1 shipped: absent means false / empty / null
_STATE_OPTIONAL = frozenset({"target_lost", "peers_active", "peers_avoided", "step_m"})
_COMMAND_FIELDS = frozenset({"command", "seq", "stamp_s", "sender"})


def _ids(what: str, name: str, v: Any) -> tuple[int, ...]:
    if not isinstance(v, list):
        raise DecodeError(f"{what}: field {name!r} must be a list of vehicle ids, got {_tname(v)}")
    if all(type(x) is int and 1 <= x <= 255 for x in v):
        return tuple(v)
    return tuple(_int(what, f"{name}[{i}]", x, 1, 255) for i, x in enumerate(v))


class PeerStateFields(NamedTuple):
    """What the peer table and its plausibility gate take of a :class:`VehicleState`, as plain
    values: ``position_m`` 3 floats ENU, ``q`` 4 floats ``[w, x, y, z]`` (renormalised)."""

    vehicle_id: int
    stamp_s: float
    mission_state: str
    position_m: list[float]
    q: list[float]
    in_air: bool
    healthy: bool


def _plain_name(v: Any) -> bool:
    """``v`` is a name :func:`_name` accepts, said without building an error (ASCII only: any
    other name takes the full check)."""
    return type(v) is str and len(v) <= MAX_NAME_CHARS and v.isascii() and v.isprintable()


_JUST_INT = {int}


def _plain_ids(v: Any) -> bool:
    """``v`` is a list of vehicle ids (integers 1..255), said in C-level steps."""
    return type(v) is list and (not v or ({*map(type, v)} == _JUST_INT and min(v) >= 1 and max(v) <= 255))


def _usual_state_values(o: dict) -> dict | None:
    """The fields of the usual :class:`VehicleState` (plain floats, ASCII names, no counter
    beyond the 64-bit range), exactly as :func:`_state_values` gives them; None for anything
    else, which then takes the checks field by field (and gets their error). The same rules,
    judged in fewer steps."""
    norm = _usual_state_norm(o)
    if norm is None:
        return None
    q = o["q"]
    return dict(
        vehicle_id=o["vehicle_id"],
        stamp_s=o["stamp_s"],
        mission_state=o["mission_state"],
        position_m=o["position_m"],
        velocity_m_s=o["velocity_m_s"],
        q=[q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm],
        reference_m=o["reference_m"],
        yaw_ref_rad=o["yaw_ref_rad"],
        flight_mode=o["flight_mode"],
        armed=o["armed"],
        in_air=o["in_air"],
        healthy=o["healthy"],
        last_error=o["last_error"],
        drops=dict(o["drops"]),
        formation_slot=o["formation_slot"],
        target_lost=o.get("target_lost", False),
        peers_active=tuple(o.get("peers_active", ())),
        peers_avoided=tuple(o.get("peers_avoided", ())),
        step_m=o.get("step_m"),
    )


_JUST_FLOAT = {float}


def _usual_state_norm(o: dict) -> float | None:
    """The norm of ``q`` of a usual :class:`VehicleState` (see :func:`_usual_state_values`),
    every other field of it checked; None when ``o`` is not one."""
    pos, vel, q, ref, step = o["position_m"], o["velocity_m_s"], o["q"], o["reference_m"], o.get("step_m")
    stamp, yaw = o["stamp_s"], o["yaw_ref_rad"]
    if not (
        type(pos) is list
        and len(pos) == 3
        and type(vel) is list
        and len(vel) == 3
        and type(q) is list
        and len(q) == 4
        and (ref is None or (type(ref) is list and len(ref) == 3))
        and (step is None or (type(step) is list and len(step) == 2))
        and type(stamp) is float
        and (yaw is None or type(yaw) is float)
    ):
        return None
    floats = [stamp, *pos, *vel, *q]
    if ref is not None:
        floats += ref
    if step is not None:
        floats += step
    if yaw is not None:
        floats.append(yaw)
    if not ({*map(type, floats)} == _JUST_FLOAT and math.isfinite(sum(floats))):
        return None
    norm = _norm4(q)
    if not abs(norm - 1.0) <= 1e-2:
        return None
    vid, slot, drops = o["vehicle_id"], o["formation_slot"], o["drops"]
    armed, in_air, healthy = o["armed"], o["in_air"], o["healthy"]
    target_lost = o.get("target_lost", False)
    active, avoided = o.get("peers_active", []), o.get("peers_avoided", [])
    last_error = o["last_error"]
    if not (
        type(vid) is int
        and 1 <= vid <= 255
        and (slot is None or (type(slot) is int and 0 <= slot <= MAX_FORMATION_SLOT))
        and type(armed) is bool
        and type(in_air) is bool
        and type(healthy) is bool
        and type(target_lost) is bool
        and _plain_name(o["mission_state"])
        and _plain_name(o["flight_mode"])
        and type(last_error) is str
        and last_error.isascii()
        and type(drops) is dict
        and (not drops or all(k.isascii() and type(n) is int and 0 <= n <= MAX_INT for k, n in drops.items()))
        and _plain_ids(active)
        and _plain_ids(avoided)
    ):
        return None
    return norm


def _norm4(q: list[float]) -> float:
    """Euclidean norm of 4 floats, summed left to right (both decoding paths use this)."""
    return math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])


def _state_values(payload: bytes | bytearray | memoryview) -> dict:
    """The fields of a :class:`VehicleState` payload, every one checked (see
    :func:`decode_state`), vectors as lists of floats."""
    w = "VehicleState"
    o = _load(w, payload, _STATE_FIELDS, _STATE_OPTIONAL)
    usual = _usual_state_values(o)
    if usual is not None:
        return usual
    return _checked_state_values(w, o)


def _checked_state_values(w: str, o: dict) -> dict:
    """:func:`_state_values` field by field: the first bad field raises its DecodeError."""
    # Lists here: VehicleState makes its (read-only) arrays once.
    q = _floats(w, "q", o["q"], 4)
    norm = _norm4(q)
    if not abs(norm - 1.0) <= 1e-2:
        raise DecodeError(f"{w}: field 'q' norm {norm:.6g} is not 1")
    drops_raw = o["drops"]
    if not isinstance(drops_raw, dict):
        raise DecodeError(f"{w}: field 'drops' must be an object of counters, got {_tname(drops_raw)}")
    drops = {_str(w, "drops key", k): _int(w, f"drops[{_short(k)}]", v, 0) for k, v in drops_raw.items()}
    step = o.get("step_m")
    return dict(
        vehicle_id=_int(w, "vehicle_id", o["vehicle_id"], 1, 255),
        stamp_s=_float(w, "stamp_s", o["stamp_s"]),
        mission_state=_name(w, "mission_state", o["mission_state"]),
        position_m=_floats(w, "position_m", o["position_m"], 3),
        velocity_m_s=_floats(w, "velocity_m_s", o["velocity_m_s"], 3),
        q=[x / norm for x in q],
        reference_m=None if o["reference_m"] is None else _floats(w, "reference_m", o["reference_m"], 3),
        yaw_ref_rad=None if o["yaw_ref_rad"] is None else _float(w, "yaw_ref_rad", o["yaw_ref_rad"]),
        flight_mode=_name(w, "flight_mode", o["flight_mode"]),
        armed=_bool(w, "armed", o["armed"]),
        in_air=_bool(w, "in_air", o["in_air"]),
        healthy=_bool(w, "healthy", o["healthy"]),
        last_error=_str(w, "last_error", o["last_error"]),
        drops=drops,
        formation_slot=None
        if o["formation_slot"] is None
        else _int(w, "formation_slot", o["formation_slot"], 0, MAX_FORMATION_SLOT),
        target_lost=_bool(w, "target_lost", o.get("target_lost", False)),
        peers_active=_ids(w, "peers_active", o.get("peers_active", [])),
        peers_avoided=_ids(w, "peers_avoided", o.get("peers_avoided", [])),
        step_m=None if step is None else _floats(w, "step_m", step, 2),
    )


def decode_state(payload: bytes | bytearray | memoryview) -> VehicleState:
    """Parse a :class:`VehicleState`; raises DecodeError naming the bad field.

    Beyond types, it checks: ``vehicle_id`` in 1..255, ``q`` within 1e-2 of unit norm (returned
    renormalised), ``drops`` values integers >= 0, ``formation_slot`` in 0..254,
    ``mission_state`` and ``flight_mode`` names (see :func:`_name_problem`), ``step_m`` null or
    2 finite numbers. Whether the id
    matches the key it came on is the caller's check (:func:`flightd.io.plausibility.peer_state_problem`).
    """
    return VehicleState(**_state_values(payload))


# The peer state as flightd's own encoder writes it (:func:`_usual_state_json`: every field,
# in its order, no whitespace), matched by one regular expression on the payload's bytes. It
# accepts a subset of what the full decoder accepts, so that a match needs no further check
# but the quaternion's norm:
# - ASCII only, so the payload is valid UTF-8;
# - the keys are fixed and distinct, strings have no escapes, no quote and no control or
#   non-ASCII character (names: at most MAX_NAME_CHARS), the drops' keys are checked for
#   duplicates after the match;
# - a float is a JSON number with a fraction or an exponent (so JSON makes it a float, with the
#   value ``float()`` gives the same text), at most 20 integer digits and a positive exponent
#   of at most two digits: always finite;
# - integers are written in their ranges (ids 1..255, a slot 0..254, counters of at most 18
#   digits), JSON's way (no leading zero).
# Anything else (another key order, whitespace, an escape, an integer where a float goes, a
# huge exponent) goes through the full decoder: the same result or its error.
_RX_EXP = rb"[eE](?:-[0-9]+|\+?0*[0-9]{1,2})"
_RX_FLOAT = rb"-?(?:0|[1-9][0-9]{0,19})(?:\.[0-9]+(?:" + _RX_EXP + rb")?|" + _RX_EXP + rb")"
_RX_ID = rb"(?:25[0-5]|2[0-4][0-9]|1[0-9][0-9]|[1-9][0-9]?)"
_RX_TEXT = rb'"[ !#-\[\]-~]*"'  # printable ASCII but the quote and the backslash
_RX_NAME = rb'"[ !#-\[\]-~]{0,%d}"' % MAX_NAME_CHARS
_RX_IDS = rb"\[(?:" + _RX_ID + rb"(?:," + _RX_ID + rb")*)?\]"
_RX_COUNT = _RX_TEXT + rb":(?:0|[1-9][0-9]{0,17})"
_RX_V = rb"(?:null|\[" + rb",".join([_RX_FLOAT] * 3) + rb"\])"
_RX_BOOL = rb"(?:true|false)"


def _cap(rx: bytes) -> bytes:
    return b"(" + rx + b")"


_PEER_STATE_RX = re.compile(
    rb'\{"v":1,"vehicle_id":' + _cap(_RX_ID)
    + rb',"stamp_s":' + _cap(_RX_FLOAT)
    + rb',"mission_state":"(' + _RX_NAME[1:-1] + rb')"'
    + rb',"position_m":\[' + rb",".join([_cap(_RX_FLOAT)] * 3) + rb"\]"
    + rb',"velocity_m_s":\[' + rb",".join([_RX_FLOAT] * 3) + rb"\]"
    + rb',"q":\[' + rb",".join([_cap(_RX_FLOAT)] * 4) + rb"\]"
    + rb',"reference_m":' + _RX_V
    + rb',"yaw_ref_rad":(?:null|' + _RX_FLOAT + rb")"
    + rb',"flight_mode":' + _RX_NAME
    + rb',"armed":' + _RX_BOOL
    + rb',"in_air":' + _cap(_RX_BOOL)
    + rb',"healthy":' + _cap(_RX_BOOL)
    + rb',"last_error":' + _RX_TEXT
    + rb',"drops":(\{(?:' + _RX_COUNT + rb"(?:," + _RX_COUNT + rb")*)?\})"
    + rb',"formation_slot":(?:null|25[0-4]|2[0-4][0-9]|1[0-9][0-9]|[1-9]?[0-9])'
    + rb',"target_lost":' + _RX_BOOL
    + rb',"peers_active":' + _RX_IDS
    + rb',"peers_avoided":' + _RX_IDS
    + rb',"step_m":(?:null|\[' + _RX_FLOAT + rb"," + _RX_FLOAT + rb"\])\}"
).fullmatch  # fmt: skip
_QUOTED = re.compile(rb'"[^"]*"').findall


def _regex_peer_state(payload: bytes | bytearray | memoryview) -> tuple | None:
    """The values of :func:`decode_peer_state`'s result for a payload in the layout of
    flightd's own encoder (see :data:`_PEER_STATE_RX`), or None for any other payload (which may
    still be valid)."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        return None
    m = _PEER_STATE_RX(payload)
    if m is None:
        return None
    vid, stamp, mission, x, y, z, qw, qx, qy, qz, in_air, healthy, drops = m.groups()
    if len(drops) > 2:  # any counters: their keys must not repeat
        keys = _QUOTED(drops)
        if len(set(keys)) != len(keys):
            return None
    q0, q1, q2, q3 = float(qw), float(qx), float(qy), float(qz)
    norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)  # as _norm4
    if not abs(norm - 1.0) <= 1e-2:
        return None
    return (
        int(vid),
        float(stamp),
        mission.decode("ascii"),
        [float(x), float(y), float(z)],
        [q0 / norm, q1 / norm, q2 / norm, q3 / norm],
        in_air == b"true",
        healthy == b"true",
    )


try:  # the same in C (setup.py builds it where a compiler is available)
    from flightd.io import _peer_state_c
except ImportError:  # pragma: no cover - a build without the extension
    _peer_state_c = None
if _peer_state_c is not None and (_peer_state_c.MAX_PAYLOAD_BYTES, _peer_state_c.MAX_NAME_CHARS) == (
    MAX_PAYLOAD_BYTES,
    MAX_NAME_CHARS,
):
    _c_peer_state = _peer_state_c.match
else:  # pragma: no cover
    _c_peer_state = None
#: the fast path :func:`decode_peer_state` takes: the compiled one where it is built
_own_layout_peer_state = _c_peer_state or _regex_peer_state
_new_tuple = tuple.__new__


def decode_peer_state(payload: bytes | bytearray | memoryview) -> PeerStateFields:
    """Check a :class:`VehicleState` payload exactly as :func:`decode_state` does (the same
    DecodeError for the same bad field) and return only what a receiving vehicle's peer table
    takes (:class:`PeerStateFields`), without building the message's arrays. A payload in the
    layout flightd's own encoder writes is matched in one step; any other is fully decoded."""
    fast = _own_layout_peer_state(payload)
    if fast is not None:
        return _new_tuple(PeerStateFields, fast)
    return _decoded_peer_state(payload)


def _decoded_peer_state(payload: bytes | bytearray | memoryview) -> PeerStateFields:
    """:func:`decode_peer_state` through the full decoder, for any payload."""
    o = _load("VehicleState", payload, _STATE_FIELDS, _STATE_OPTIONAL)
    norm = _usual_state_norm(o)
    if norm is not None:
        q = o["q"]
        return PeerStateFields(
            o["vehicle_id"],
            o["stamp_s"],
            o["mission_state"],
            o["position_m"],
            [q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm],
            o["in_air"],
            o["healthy"],
        )
    v = _checked_state_values("VehicleState", o)
    return PeerStateFields(
        v["vehicle_id"], v["stamp_s"], v["mission_state"], v["position_m"], v["q"], v["in_air"], v["healthy"]
    )


def decode_command(payload: bytes | bytearray | memoryview) -> Command:
    """Parse a :class:`Command`; raises DecodeError naming the bad field (e.g. an unknown command)."""
    w = "Command"
    o = _load(w, payload, _COMMAND_FIELDS)
    cmd = _str(w, "command", o["command"])
    if cmd not in COMMANDS:
        raise DecodeError(f"{w}: field 'command': unknown command {_short(cmd)}; known: {sorted(COMMANDS)}")
    return Command(
        command=cmd,
        seq=_int(w, "seq", o["seq"], 0),
        stamp_s=_float(w, "stamp_s", o["stamp_s"]),
        sender=_name(w, "sender", o["sender"]),
    )
