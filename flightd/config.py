"""Vehicle configuration: load, validate and report every problem at once.

Runs in whichever thread loads a config: the daemon's main thread at start-up, ``flightd
check``, the scenario runner. One YAML file per vehicle. It may name a shared fleet file with
``include: FILE`` (relative to the vehicle file); the fleet file supplies defaults for every
section and the vehicle file's values win (a deep merge, lists replaced whole). Every key is
declared once in :mod:`flightd.config_keys`; the reference generated from it is
``docs/config-reference.md`` (``python -m flightd.config --markdown`` prints it).

:func:`load_vehicle_config` returns a :class:`VehicleConfig` or raises
:class:`flightd.errors.ConfigError` whose ``problems`` are ``(file, key_path, reason)`` triples,
one per problem (unknown key, wrong type, out-of-range value, violated gain condition, ...).
:func:`check_files` adds the cross-file checks of a fleet (duplicate vehicle id, duplicate slot,
port clash) and is what ``flightd check`` runs; :func:`check_report` also returns the warnings
(allowed, but worth saying), in the same triples.

Units are in the key names (``_m``, ``_s``, ``_hz``, ``_deg``, ``_rad_s``). World frame ENU.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import os
import re
import sys
from dataclasses import field
from typing import Any

import yaml

from flightd.config_keys import (
    GAIN_KEYS,
    KEYS,
    ArduPilotConfig,
    ControlConfig,
    FormationConfig,
    Key,
    MissionConfig,
    MocapGateConfig,
    PlannerConfig,
    SafetyConfig,
    ZenohSettings,
    built_from_keys,
    reference_markdown,
)
from flightd.control.position import PositionGains, position_gain_violations, position_gain_warnings
from flightd.errors import ConfigError
from flightd.planning.surround import (
    PlannerParams,
    circling_closing_speed_m_s,
    collision_hinge_m,
    planner_param_violations,
)
from flightd.timing import mocap_window_violations

__all__ = [
    "ArduPilotConfig",
    "ControlConfig",
    "FormationConfig",
    "MissionConfig",
    "MocapGateConfig",
    "PlannerConfig",
    "SafetyConfig",
    "VehicleConfig",
    "ZenohSettings",
    "check_files",
    "check_report",
    "format_problem",
    "load_vehicle_config",
    "make_planner_params",
    "validate",
    "validate_all",
]

_MISSING = object()

#: one problem or warning: (file, key path, reason)
Problem = tuple[str, str, str]


def _tree(keys: tuple[Key, ...]) -> dict[str, Any]:
    """The declared keys as nested dicts whose leaves are :class:`Key` (the YAML's shape)."""
    root: dict[str, Any] = {}
    for key in keys:
        *sections, leaf = key.path.split(".")
        node = root
        for sec in sections:
            node = node.setdefault(sec, {})
        node[leaf] = key
    return root


SCHEMA: dict[str, Any] = _tree(KEYS)


@built_from_keys("", defaults=False)
class VehicleConfig:
    """A validated vehicle configuration (every field checked, defaults filled in).

    Fields: ``path`` (the vehicle file), one per key (see ``docs/config-reference.md``; e.g.
    ``vehicle.id`` is ``vehicle_id``, ``mocap.forward`` is ``mocap_forward``), one per section
    (``formation``, ``planner``, ``control``, ``mission``, ``safety``, ``zenoh``, ``ardupilot``)
    and ``raw`` (the merged YAML).
    """

    path: str
    raw: dict = field(repr=False, default_factory=dict)

    @property
    def body(self) -> str:
        return f"uav{self.vehicle_id}"

    @property
    def mavlink_port(self) -> int | None:
        return _url_port(self.mavlink_url)


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------


class _Problems:
    def __init__(self, file: str):
        self.file = file
        self.items: list[Problem] = []

    def add(self, key_path: str, reason: str, file: str | None = None):
        self.items.append((file or self.file, key_path, reason))


def _read_yaml(path: str, probs: _Problems, key_path: str = "") -> dict | None:
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except FileNotFoundError:
        probs.add(key_path or "(file)", f"file not found: {path}")
        return None
    except OSError as exc:
        probs.add(key_path or "(file)", f"cannot read {path}: {exc.strerror or exc}")
        return None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        probs.add(key_path or "(file)", f"not valid YAML{where}: {getattr(exc, 'problem', exc)}", path)
        return None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        probs.add(key_path or "(file)", f"top level must be a mapping, got {type(data).__name__}", path)
        return None
    return data


def _deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _coerce(f: Key, v, key: str, probs: _Problems, file: str):
    """Check one leaf; returns the value or _MISSING after recording a problem."""

    def bad(reason):
        probs.add(key, reason, file)
        return _MISSING

    k = f.kind
    if k == "bool":
        if not isinstance(v, bool):
            return bad(f"expected true or false, got {v!r}")
        return v
    if k in ("str", "str_or_null"):
        if v is None and k == "str_or_null":
            return None
        if not isinstance(v, str):
            return bad(f"expected a string, got {type(v).__name__} {v!r}")
        if f.choices and v not in f.choices:
            return bad(f"must be one of {', '.join(f.choices)} (got {v!r})")
        return v
    if k == "int":
        if not isinstance(v, int) or isinstance(v, bool):
            return bad(f"expected an integer, got {type(v).__name__} {v!r}")
        return _range(f, v, key, probs, file)
    if k == "float":
        if not _is_number(v):
            return bad(f"expected a number, got {type(v).__name__} {v!r}")
        if not math.isfinite(v):
            return bad(f"must be finite (got {v})")
        return _range(f, float(v), key, probs, file)
    if k in ("vec3", "float_or_vec3"):
        if k == "float_or_vec3" and _is_number(v):
            v = [v, v, v]
        if not isinstance(v, list) or len(v) != 3 or not all(_is_number(x) for x in v):
            return bad(f"expected a list of 3 numbers [x, y, z], got {v!r}")
        if not all(math.isfinite(x) for x in v):
            return bad(f"must be finite (got {v})")
        return [float(x) for x in v]
    if k == "list_str":
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            return bad(f"expected a list of strings, got {v!r}")
        return list(v)
    if k == "list_int":
        if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
            return bad(f"expected a list of integers, got {v!r}")
        return list(v)
    raise AssertionError(f"unknown field kind {k}")


def _range(f: Key, v, key, probs, file):
    def num(x):
        return str(x) if f.kind == "int" else f"{x:g}"

    if f.lo is not None and (v <= f.lo if f.lo_open else v < f.lo):
        probs.add(key, f"must be {'>' if f.lo_open else '>='} {num(f.lo)} (got {num(v)})", file)
        return _MISSING
    if f.hi is not None and (v >= f.hi if f.hi_open else v > f.hi):
        probs.add(key, f"must be {'<' if f.hi_open else '<='} {num(f.hi)} (got {num(v)})", file)
        return _MISSING
    return v


def _walk(schema: dict, data: dict, prefix: str, probs: _Problems, origin: dict) -> dict:
    """Validate ``data`` against ``schema``; returns a dict with defaults filled in."""
    out: dict = {}
    for key in data:
        if key not in schema:
            path = f"{prefix}{key}"
            close = difflib.get_close_matches(str(key), list(schema), n=1)
            hint = f" (did you mean {prefix}{close[0]}?)" if close else ""
            probs.add(path, f"unknown key{hint}", origin.get(path, probs.file))
    for key, spec in schema.items():
        path = f"{prefix}{key}"
        file = origin.get(path, probs.file)
        if isinstance(spec, dict):
            sub = data.get(key, {})
            if sub is None:
                sub = {}
            if not isinstance(sub, dict):
                probs.add(path, f"expected a mapping (section), got {type(sub).__name__}", file)
                sub = {}
            out[key] = _walk(spec, sub, path + ".", probs, origin)
            continue
        if key in data:
            val = _coerce(spec, data[key], path, probs, file)
        elif spec.required:
            probs.add(path, "required key is missing", file)
            val = _MISSING
        else:
            val = copy.deepcopy(spec.default)
        out[key] = val
    return out


def _origins(data: dict, file: str, prefix: str = "", out: dict | None = None) -> dict:
    """Which file each key path came from (for messages after an include merge)."""
    out = {} if out is None else out
    for k, v in data.items():
        path = f"{prefix}{k}"
        out[path] = file
        if isinstance(v, dict):
            _origins(v, file, path + ".", out)
    return out


_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/(.+)$")
_URL_RE = re.compile(r"^(udpin|udpout|tcpin|tcpout|udp|tcp|serial)://(.*)$")


def _url_port(url: str) -> int | None:
    """The port of a MAVSDK URL (None for serial or no port)."""
    m = _URL_RE.match(url)
    if not m or m.group(1) == "serial":
        return None
    hostport = m.group(2)
    if ":" not in hostport:
        return None
    try:
        return int(hostport.rsplit(":", 1)[1])
    except ValueError:
        return None


def _endpoint_port(ep: str) -> int | None:
    m = _ENDPOINT_RE.match(ep)
    if not m or ":" not in m.group(2):
        return None
    try:
        return int(m.group(2).rsplit(":", 1)[1].split("#", 1)[0])
    except ValueError:
        return None


def _check_mavlink_url(url: str, probs: _Problems, file: str):
    key = "vehicle.mavlink_url"
    m = _URL_RE.match(url)
    if not m:
        probs.add(
            key,
            f"not a MAVSDK URL (udpin://HOST:PORT, udpout://, tcpin://, tcpout://, serial://): {url!r}",
            file,
        )
        return
    if m.group(1) == "serial":
        if not m.group(2):
            probs.add(key, "serial URL needs a device path", file)
        return
    hostport = m.group(2)
    host, _, port = hostport.rpartition(":")
    if not host:
        probs.add(key, f"a host is required (MAVSDK rejects {m.group(1)}://:PORT): {url!r}", file)
    elif host == "localhost":
        probs.add(key, "use 127.0.0.1, MAVSDK does not resolve 'localhost'", file)
    if not port.isdigit() or not 0 < int(port) < 65536:
        probs.add(key, f"port must be 1..65535 (got {port!r})", file)


def _check_endpoints(eps: list[str], key: str, probs: _Problems, file: str):
    for i, ep in enumerate(eps):
        if not _ENDPOINT_RE.match(ep):
            probs.add(f"{key}[{i}]", f"not a Zenoh endpoint like tcp/127.0.0.1:7447 (got {ep!r})", file)
            continue
        port = _endpoint_port(ep)
        if port is not None and not 0 < port < 65536:
            probs.add(f"{key}[{i}]", f"port must be 1..65535 (got {port})", file)


def _semantic_checks(v: dict, probs: _Problems, warns: _Problems, origin: dict, base_dir: str):
    """Checks that need several keys together. Only runs on keys that passed their own checks.

    ``warns`` collects what is allowed but worth saying (it does not fail the check)."""

    def at(path):
        return origin.get(path, probs.file)

    veh, form, ctl, saf, pl = v["vehicle"], v["formation"], v["control"], v["safety"], v["planner"]
    if isinstance(veh["mavlink_url"], str):
        _check_mavlink_url(veh["mavlink_url"], probs, at("vehicle.mavlink_url"))
    for key in ("listen", "connect"):
        if isinstance(v["zenoh"][key], list):
            _check_endpoints(v["zenoh"][key], f"zenoh.{key}", probs, at(f"zenoh.{key}"))
    cf = v["zenoh"]["config_file"]
    if isinstance(cf, str):
        full = cf if os.path.isabs(cf) else os.path.join(base_dir, cf)
        if not os.path.isfile(full):
            probs.add("zenoh.config_file", f"file not found: {cf}", at("zenoh.config_file"))
        else:
            v["zenoh"]["config_file"] = full
    elif v["zenoh"]["mode"] == "peer" and v["zenoh"]["listen"] == [] and v["zenoh"]["connect"] == []:
        if not v["zenoh"]["multicast"]:
            probs.add(
                "zenoh",
                "peer mode with no listen/connect endpoints, no multicast and no config_file "
                "cannot reach anyone",
                at("zenoh"),
            )
    # A port used twice inside one vehicle's own endpoints.
    seen: dict[int, str] = {}
    ports = []
    if isinstance(veh["mavlink_url"], str):
        ports.append(("vehicle.mavlink_url", _url_port(veh["mavlink_url"])))
    if isinstance(v["zenoh"]["listen"], list):
        ports += [(f"zenoh.listen[{i}]", _endpoint_port(e)) for i, e in enumerate(v["zenoh"]["listen"])]
    for key, port in ports:
        if port is None:
            continue
        if port in seen:
            probs.add(key, f"port clash: port {port} is also used by {seen[port]}", at(key))
        else:
            seen[port] = key

    vid = veh["id"]
    peers = v["peers"]
    if isinstance(peers, list):
        for i, p in enumerate(peers):
            if not 1 <= p <= 254:
                probs.add(f"peers[{i}]", f"vehicle id must be 1..254 (got {p})", at("peers"))
            if p == vid:
                probs.add(f"peers[{i}]", f"a vehicle cannot be its own peer (id {p})", at("peers"))
        dup = {p for p in peers if peers.count(p) > 1}
        if dup:
            probs.add("peers", f"duplicate peer ids {sorted(dup)}", at("peers"))
    if _ok(form["slots"], form["slot"]):
        if form["slot"] >= form["slots"]:
            probs.add(
                "formation.slot",
                f"slot {form['slot']} outside 0..{form['slots'] - 1} (formation.slots = {form['slots']})",
                at("formation.slot"),
            )
        if isinstance(peers, list) and form["slots"] != 1 + len(peers):
            probs.add(
                "formation.slots",
                f"{form['slots']} slots but 1 + {len(peers)} peers = {1 + len(peers)} vehicles",
                at("formation.slots"),
            )

    # Controller gain conditions (eq. 5 and the vehicle's needs).
    if _ok(*(ctl[k] for k in GAIN_KEYS), veh["mass_kg"], veh["max_thrust_n"], saf["max_tilt_deg"]):
        gains = PositionGains(**{k: ctl[k] for k in GAIN_KEYS})
        for msg in position_gain_violations(
            gains, mass_kg=veh["mass_kg"], max_thrust_n=veh["max_thrust_n"], max_tilt_deg=saf["max_tilt_deg"]
        ):
            probs.add("control", f"gain condition violated: {msg}", at("control"))
        for msg in position_gain_warnings(gains):
            warns.add("control.k_t", msg, at("control.k_t"))
        ctl["_gains"] = gains
        if _ok(pl["max_speed_m_s"]) and gains.cruise_speed_xy_m_s < pl["max_speed_m_s"]:
            probs.add(
                "planner.max_speed_m_s",
                f"planner max speed {pl['max_speed_m_s']:g} m/s exceeds the controller's cruise speed "
                f"k_b b_xy / k_a = {gains.cruise_speed_xy_m_s:g} m/s: the reference would run away",
                at("planner.max_speed_m_s"),
            )
    if _ok(veh["hover_thrust_norm"], veh["mass_kg"], veh["max_thrust_n"]):
        implied = veh["mass_kg"] * 9.80665 / veh["max_thrust_n"]
        if implied >= 1.0:
            probs.add(
                "vehicle.max_thrust_n",
                f"max thrust {veh['max_thrust_n']:g} N cannot lift {veh['mass_kg']:g} kg",
                at("vehicle.max_thrust_n"),
            )

    # The hover-thrust estimate starts from the configured value, inside its bounds.
    hte = ctl["hover_thrust_estimator"]
    if _ok(hte["min_norm"], hte["max_norm"], veh["hover_thrust_norm"]) and not (
        hte["min_norm"] < veh["hover_thrust_norm"] < hte["max_norm"]
    ):
        probs.add(
            "control.hover_thrust_estimator",
            f"need min_norm {hte['min_norm']:g} < vehicle.hover_thrust_norm {veh['hover_thrust_norm']:g}"
            f" < max_norm {hte['max_norm']:g}",
            at("control.hover_thrust_estimator"),
        )

    # Rates: the planner cannot run faster than the control loop.
    if _ok(ctl["rate_hz"], pl["rate_hz"]) and pl["rate_hz"] > ctl["rate_hz"]:
        probs.add(
            "planner.rate_hz",
            f"planner rate {pl['rate_hz']:g} Hz above control rate {ctl['rate_hz']:g} Hz",
            at("planner.rate_hz"),
        )
    if ctl["trigger"] == "mocap" and _ok(ctl["rate_hz"], ctl["mocap_window_ms"]):
        # the schedule's own rules (windows of neighbouring ticks must stay well apart)
        hold_ms = ctl["mocap_hold_ms"]
        budget_ms = ctl["mocap_jitter_budget_ms"]
        for param, msg in mocap_window_violations(
            1.0 / ctl["rate_hz"],
            ctl["mocap_window_ms"] / 1000.0,
            None if hold_ms is _MISSING else hold_ms / 1000.0,
            None if budget_ms is _MISSING else budget_ms / 1000.0,
        ):
            if param == "hold_s":
                probs.add(
                    "control.mocap_hold_ms", f"{msg} (control.mocap_window_ms)", at("control.mocap_hold_ms")
                )
            elif param == "jitter_budget_s":
                probs.add(
                    "control.mocap_jitter_budget_ms",
                    f"{msg} (control.mocap_window_ms)",
                    at("control.mocap_jitter_budget_ms"),
                )
            else:
                probs.add("control.mocap_window_ms", msg, at("control.mocap_window_ms"))
    if _ok(ctl["slice_us"]) and 0 < ctl["slice_us"] < 100:
        msg = f"{ctl['slice_us']} us is below the kernel's shortest slice, 100 us (0: the default)"
        probs.add("control.slice_us", msg, at("control.slice_us"))
    if _ok(ctl["rate_hz"], saf["loop_budget_s"]) and saf["loop_budget_s"] < 2.0 / ctl["rate_hz"]:
        probs.add(
            "safety.loop_budget_s",
            f"budget {saf['loop_budget_s']:g} s is below two control periods ({2.0 / ctl['rate_hz']:g} s)",
            at("safety.loop_budget_s"),
        )

    # Geofence box and what must fit in it.
    lo, hi = saf["geofence_min_m"], saf["geofence_max_m"]
    if _ok(lo, hi):
        for i, axis in enumerate("xyz"):
            if not lo[i] < hi[i]:
                probs.add(
                    "safety.geofence_max_m",
                    f"{axis}: max {hi[i]:g} must be above min {lo[i]:g}",
                    at("safety.geofence_max_m"),
                )
        if _ok(form["altitude_m"]) and not lo[2] < form["altitude_m"] < hi[2]:
            probs.add(
                "formation.altitude_m",
                f"altitude {form['altitude_m']:g} m outside the geofence z range {lo[2]:g}..{hi[2]:g} m",
                at("formation.altitude_m"),
            )
    if _ok(saf["mocap_timeout_s"], ctl["rate_hz"]) and saf["mocap_timeout_s"] < 2.0 / ctl["rate_hz"]:
        probs.add(
            "safety.mocap_timeout_s", "timeout shorter than two control periods", at("safety.mocap_timeout_s")
        )

    # The mocap arena: a box, and the geofence inside it (a pose outside the arena is refused, so
    # a fence beyond it could never be reached with a valid pose).
    moc = v["mocap"]
    alo, ahi = moc["arena_min_m"], moc["arena_max_m"]
    if _ok(alo, ahi):
        bad_axes = [axis for i, axis in enumerate("xyz") if not alo[i] < ahi[i]]
        for axis in bad_axes:
            probs.add("mocap.arena_max_m", f"{axis}: max must be above min", at("mocap.arena_max_m"))
        if not bad_axes and _ok(lo, hi):
            out = [
                f"{axis}: geofence {lo[i]:g}..{hi[i]:g} m beyond the arena {alo[i]:g}..{ahi[i]:g} m"
                for i, axis in enumerate("xyz")
                if lo[i] < alo[i] or hi[i] > ahi[i]
            ]
            if out:
                probs.add(
                    "mocap.arena_min_m",
                    "the arena must contain safety.geofence: " + "; ".join(out),
                    at("mocap.arena_min_m"),
                )
    warn_s, max_s = saf["mocap_latency_warn_s"], saf["mocap_latency_max_s"]
    if _ok(warn_s, max_s) and not max_s > warn_s:
        probs.add(
            "safety.mocap_latency_max_s",
            f"{max_s:g} s must be above safety.mocap_latency_warn_s ({warn_s:g} s)",
            at("safety.mocap_latency_max_s"),
        )

    # The planner's own parameter conditions, and whether the formation fits its collision hinge.
    if all(_ok(x) for x in pl.values()) and _ok(*form.values()):
        params = make_planner_params_from(pl, form)
        bad = planner_param_violations(params)
        for msg in bad:
            probs.add("planner", f"planner condition violated: {msg}", at("planner"))
        n = form["slots"]
        if not bad and n >= 2:
            _check_ring_spacing(params, n, probs, warns, at("planner.safety_distance_m"))


def _check_ring_spacing(params: PlannerParams, n: int, probs: _Problems, warns: _Problems, file: str):
    """Ring neighbours of n slots, 2 d_iT sin(π/n) apart, must sit outside the collision hinge.

    Inside where the hinge starts for a vehicle that does not close in (c + margin), the planner
    pushes every pair of neighbours apart against the target-distance term, and the slots never
    spread evenly: a problem. Inside where it starts while circling (the lookahead along the
    circling speed towards the neighbour ahead), the formation spreads but circles slower than
    ``circling_rate_rad_s``: a warning.
    """
    spacing = params.spacing_m(n)
    still = collision_hinge_m(params)
    key = "planner.safety_distance_m"
    if spacing <= still:
        probs.add(
            key,
            f"neighbour spacing 2 r sin(pi/n) = {spacing:.3f} m of {n} slots on the formation circle is "
            f"not above where the planner's collision hinge starts, safety distance + collision margin "
            f"= {still:.3f} m: the slots can never spread evenly",
            file,
        )
        return
    closing = circling_closing_speed_m_s(params, n)
    moving = collision_hinge_m(params, closing)
    if spacing <= moving:
        warns.add(
            key,
            f"neighbour spacing {spacing:.3f} m of {n} slots is inside the collision hinge while "
            f"circling ({still:.3f} m + lookahead {params.collision_lookahead_s:g} s x {closing:.3f} m/s "
            f"towards the neighbour ahead = {moving:.3f} m): the formation circles slower than "
            "formation.circling_rate_rad_s",
            file,
        )


def _ok(*vals) -> bool:
    return all(x is not _MISSING for x in vals)


def make_planner_params_from(pl: dict, form: dict) -> PlannerParams:
    """PlannerParams from the validated ``planner`` and ``formation`` sections (dicts).

    Keys that set a planner field unchanged are those declared with ``core="PlannerParams.x"``;
    three differ in form: ``planner.rate_hz`` gives ``period_s = 1 / rate_hz``,
    ``formation.direction`` signs ``circling_rate_rad_s`` (cw negative), and
    ``planner.reanchor_distance_m`` is ``reference_leash_m`` in ``own_position: reference``
    (0, eq. 25 as printed, in ``measured``). The planner's other fields keep its own defaults.
    """
    sections = {"planner": pl, "formation": form}
    kwargs: dict[str, Any] = {}
    for key in _PLANNER_KEYS:
        section, _, name = key.path.partition(".")
        kwargs[key.core.partition(".")[2]] = sections[section][name]
    sign = 1.0 if form["direction"] == "ccw" else -1.0
    kwargs["circling_rate_rad_s"] = sign * form["circling_rate_rad_s"]
    kwargs["period_s"] = 1.0 / pl["rate_hz"]
    kwargs["reference_leash_m"] = pl["reanchor_distance_m"] if pl["own_position"] == "reference" else 0.0
    return PlannerParams(**kwargs)


_PLANNER_KEYS = tuple(k for k in KEYS if k.core.startswith("PlannerParams."))


def make_planner_params(cfg: VehicleConfig) -> PlannerParams:
    """PlannerParams for this vehicle's planner."""
    return make_planner_params_from(cfg.planner.__dict__, cfg.formation.__dict__)


def _load_merged(path: str, probs: _Problems) -> tuple[dict | None, dict]:
    data = _read_yaml(path, probs)
    if data is None:
        return None, {}
    origin = _origins(data, path)
    inc = data.get("include")
    if inc is None:
        return data, origin
    if not isinstance(inc, str):
        return data, origin  # the key walk reports the wrong type
    full = inc if os.path.isabs(inc) else os.path.join(os.path.dirname(os.path.abspath(path)), inc)
    fleet = _read_yaml(full, probs, "include")
    if fleet is None:
        return data, origin
    if "include" in fleet:
        probs.add("include", "a fleet file may not include another file", full)
        fleet = {k: x for k, x in fleet.items() if k != "include"}
    if "vehicle" in fleet and isinstance(fleet["vehicle"], dict) and "id" in fleet["vehicle"]:
        probs.add("vehicle.id", "belongs in the vehicle file, not the shared fleet file", full)
    merged = _deep_merge(fleet, data)
    forigin = _origins(fleet, full)
    forigin.update(origin)
    return merged, forigin


def validate_all(path: str) -> tuple[VehicleConfig | None, list[Problem], list[Problem]]:
    """Load and validate one vehicle file. Returns (config or None, problems, warnings).

    The config is None when there is any problem; warnings never prevent it."""
    probs, warns = _Problems(path), _Problems(path)
    data, origin = _load_merged(path, probs)
    if data is None:
        return None, probs.items, warns.items
    v = _walk(SCHEMA, data, "", probs, origin)
    _semantic_checks(v, probs, warns, origin, os.path.dirname(os.path.abspath(path)))
    if probs.items:
        return None, probs.items, warns.items
    return _build(path, v, data), [], warns.items


def validate(path: str) -> tuple[VehicleConfig | None, list[Problem]]:
    """Load and validate one vehicle file. Returns (config or None, problems)."""
    cfg, problems, _ = validate_all(path)
    return cfg, problems


def _build(path: str, v: dict, raw: dict) -> VehicleConfig:
    """The typed config from the validated values: each key's value lands on its ``attr``."""
    top: dict[str, Any] = {"path": path, "raw": raw}
    sections: dict[str, dict[str, Any]] = {name: {} for name in _SECTIONS}
    for key in KEYS:
        if key.attr is None:
            continue
        node = v
        for part in key.path.split("."):
            node = node[part]
        owner, _, name = key.attr.rpartition(".")
        (sections[owner] if owner else top)[name] = key.to_attr(node)
    sections["control"]["gains"] = v["control"]["_gains"]
    if not top["mocap_self_key"]:
        top["mocap_self_key"] = f"mocap/uav{top['vehicle_id']}/pose"
    for name, cls in _SECTIONS.items():
        top[name] = cls(**sections[name])
    return VehicleConfig(**top)


_SECTIONS: dict[str, type] = {
    f.name: f.type
    for f in dataclasses.fields(VehicleConfig)
    if isinstance(f.type, type) and dataclasses.is_dataclass(f.type)
}


def load_vehicle_config(path: str) -> VehicleConfig:
    """Load and validate; raises :class:`ConfigError` listing every problem."""
    cfg, problems = validate(path)
    if problems:
        raise ConfigError(problems)
    assert cfg is not None
    return cfg


def check_files(paths: list[str]) -> tuple[list[VehicleConfig], list[Problem]]:
    """Validate each file, then the fleet they form together: (valid configs, problems).

    Cross-file problems: the same vehicle id twice, the same formation slot twice, and a
    MAVLink or Zenoh listen port used by two vehicles (``port clash``).
    """
    configs, problems, _ = check_report(paths)
    return configs, problems


def check_report(paths: list[str]) -> tuple[list[VehicleConfig], list[Problem], list[Problem]]:
    """:func:`check_files` plus the warnings of every file: (configs, problems, warnings)."""
    configs: list[VehicleConfig] = []
    problems: list[Problem] = []
    warnings: list[Problem] = []
    for p in paths:
        cfg, probs, warns = validate_all(p)
        problems += probs
        warnings += warns
        if cfg is not None:
            configs.append(cfg)
    ids: dict[int, str] = {}
    slots: dict[int, str] = {}
    ports: dict[int, tuple[str, str]] = {}
    for cfg in configs:
        if cfg.vehicle_id in ids:
            problems.append(
                (
                    cfg.path,
                    "vehicle.id",
                    f"duplicate vehicle id {cfg.vehicle_id} (also in {ids[cfg.vehicle_id]})",
                )
            )
        else:
            ids[cfg.vehicle_id] = cfg.path
        if cfg.formation.slot in slots:
            problems.append(
                (
                    cfg.path,
                    "formation.slot",
                    f"duplicate slot {cfg.formation.slot} (also in {slots[cfg.formation.slot]})",
                )
            )
        else:
            slots[cfg.formation.slot] = cfg.path
        own = [("vehicle.mavlink_url", cfg.mavlink_port)]
        own += [(f"zenoh.listen[{i}]", _endpoint_port(e)) for i, e in enumerate(cfg.zenoh.listen)]
        for key, port in own:
            if port is None:
                continue
            if port in ports:
                ofile, okey = ports[port]
                problems.append((cfg.path, key, f"port clash: port {port} is also used by {okey} in {ofile}"))
            else:
                ports[port] = (cfg.path, key)
    if len(configs) > 1:
        for cfg in configs:
            others = {c.vehicle_id for c in configs if c is not cfg}
            missing = others - set(cfg.peers)
            if missing:
                problems.append(
                    (
                        cfg.path,
                        "peers",
                        f"vehicles {sorted(missing)} checked together with this one are not listed as peers",
                    )
                )
    return configs, problems, warnings


def format_problem(problem: Problem) -> str:
    """``FILE: KEY.PATH: reason`` (one line)."""
    f, k, r = problem
    return f"{f}: {k}: {r}"


def format_warning(warning: Problem) -> str:
    """``FILE: KEY.PATH: warning: reason`` (one line)."""
    f, k, r = warning
    return f"{f}: {k}: warning: {r}"


def main(argv: list[str] | None = None) -> int:
    """``python -m flightd.config --markdown``: print the key reference (docs/config-reference.md)."""
    argv = sys.argv[1:] if argv is None else argv
    if argv != ["--markdown"]:
        print("usage: python -m flightd.config --markdown", file=sys.stderr)
        return 2
    sys.stdout.write(reference_markdown())
    return 0


if __name__ == "__main__":
    sys.exit(main())
