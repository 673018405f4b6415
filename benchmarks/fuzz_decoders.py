"""The long fuzz run of every network decoder and of the simulator's MAVLink input.

    python benchmarks/fuzz_decoders.py [--inputs 100000] [--frames 10000] [--seed 1] [--no-mavlink]
    python benchmarks/fuzz_decoders.py --engine atheris --decoder pose [-- libFuzzer options]

Decoders (CDR PoseStamped, VehicleState, Command), per decoder ``--inputs`` inputs: byte-level
mutations of valid seeds, valid-shaped messages with fields set to values on a rule's edge,
arbitrary bytes, and fresh valid messages. For each input: the decoder returns or raises
DecodeError (anything else is a bug), it accepts exactly what the reference decoder of
tests/fuzzing.py accepts, with the same values, and valid messages round-trip. Rejections are
counted by the rule that refused them. A batch of 1000 inputs taking more than 20 s is a hang.

MAVLink, per autopilot flavour ``--frames`` datagrams over UDP on loopback to a simulator
process: half with an exactly known effect on the simulator's counters (bad CRCs, truncations,
unknown ids, NaN and out-of-range setpoints, unknown commands and parameters, oversize and empty
datagrams, garbage bytes), half valid-CRC frames with random fields. Checks: every exact count
matches, no handler raised, the vehicle is disarmed where it stood, heartbeats keep coming and a
valid client is still answered.

``--engine atheris`` (``pip install -e '.[fuzz]'``) runs one decoder under atheris, coverage-guided,
with the same checks, seeded from the valid seeds; it runs until libFuzzer's ``-runs`` or
``-max_total_time`` and exits non-zero on the first bug.

Exit status: 0 when no check failed. Run it under the full-stack lock (it starts a simulator).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import random
import signal
import socket
import sys
import tempfile
import time
from collections import Counter

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from flightd.errors import DecodeError
from flightd.io import cdr, wire
from tests import fuzzing as fz

EDGE = [
    1.0, 0, -1, 1, 255, 256, 254, 2**63 - 1, 2**63, -(2**63) - 1, 10**400, True, False, None, "",
    "\ud800", "a\nb", "\x00", "x" * 65, "x" * 64, "start", "fly", "1", math.nan, math.inf, -math.inf,
    [], [1.0, 0.0], [1.0, 0.0, 0.0, 0.0, 0.0], [math.nan, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0],
    [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 10**400], [1, 2, 3], [0], [1, 256], {}, {"k": -1}, {"k": 2**63},
    {"\ud800": 1}, {"k": 1.0}, [[[[]]]], 1e308, -0.0, 5e-324,
]  # fmt: skip


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang


# --- input generators ------------------------------------------------------------------------


def valid_pose(rng: random.Random) -> bytes:
    q = [rng.gauss(0, 1) for _ in range(4)]
    n = math.sqrt(sum(x * x for x in q)) or 1.0
    name = "".join(rng.choice("abcxyz_/é摄") for _ in range(rng.randrange(0, 30)))
    pose = cdr.Pose(
        rng.uniform(-1e9, 2e9), name, [rng.uniform(-1e3, 1e3) for _ in range(3)], [x / n for x in q]
    )
    return cdr.encode_pose_stamped(pose, big_endian=rng.random() < 0.3)


def structured_pose(rng: random.Random) -> bytes:
    """A valid pose with one or two aspects set on or over an edge."""
    b = bytearray(valid_pose(rng))
    strlen = int.from_bytes(b[12:16], "little" if b[1] == 1 else "big")
    order = "little" if b[1] == 1 else "big"
    for _ in range(rng.randint(1, 2)):
        k = rng.randrange(7)
        if k == 0:
            b[0:4] = rng.choice(
                [b"\x00\x02\x00\x00", b"\x00\x03\x00\x00", b"\x01\x00\x00\x00", rng.randbytes(4)]
            )
        elif k == 1:
            b[8:12] = rng.choice([999_999_999, 10**9, 2**32 - 1]).to_bytes(4, order)
        elif k == 2:
            b[12:16] = rng.choice([0, strlen - 1, strlen + 1, 257, 258, 2**31, 2**32 - 1]).to_bytes(4, order)
        elif k == 3 and 1 < strlen and 16 + strlen <= len(b):
            b[16 + rng.randrange(strlen)] = rng.choice([0, 0xFF, 0xC0, 0xED])
        elif k == 4 and len(b) >= 76:
            off = len(b) - 56 + 8 * rng.randrange(7)
            b[off : off + 8] = fz.struct.pack(
                "<d" if order == "little" else ">d", rng.choice(fz._INTERESTING_64)
            )
        elif k == 5:
            b += rng.choice([bytes(rng.randint(1, 9)), rng.randbytes(rng.randint(1, 9))])
        else:
            b = b[: rng.randrange(len(b) + 1)]
    return bytes(b)


def valid_state(rng: random.Random) -> bytes:
    q = [rng.gauss(0, 1) for _ in range(4)]
    n = math.sqrt(sum(x * x for x in q)) or 1.0
    return wire.encode_state(
        wire.VehicleState(
            vehicle_id=rng.randint(1, 255),
            stamp_s=rng.uniform(0, 2e9),
            mission_state=rng.choice(["track", "ready", "hold", "failsafe", "é"]),
            position_m=[rng.uniform(-50, 50) for _ in range(3)],
            velocity_m_s=[rng.uniform(-5, 5) for _ in range(3)],
            q=[x / n for x in q],
            reference_m=None if rng.random() < 0.3 else [rng.uniform(-50, 50) for _ in range(3)],
            yaw_ref_rad=None if rng.random() < 0.3 else rng.uniform(-4, 4),
            flight_mode=rng.choice(["OFFBOARD", "HOLD", ""]),
            armed=rng.random() < 0.5,
            in_air=rng.random() < 0.5,
            healthy=rng.random() < 0.5,
            last_error=rng.choice(["", "mocap lost\nfor 0.3 s", "ö"]),
            drops={f"k{i}": rng.randrange(2**63) for i in range(rng.randrange(4))},
            formation_slot=None if rng.random() < 0.3 else rng.randrange(255),
            target_lost=rng.random() < 0.5,
            peers_active=tuple(rng.sample(range(1, 256), rng.randrange(4))),
            peers_avoided=tuple(rng.sample(range(1, 256), rng.randrange(3))),
        )
    )


def valid_command(rng: random.Random) -> bytes:
    return wire.encode_command(
        wire.Command(
            rng.choice(sorted(wire.COMMANDS)),
            rng.randrange(2**63),
            rng.uniform(0, 2e9),
            rng.choice(["flightd-ctl", "gcs", "é", "x" * 64]),
        )
    )


def structured_json(rng: random.Random, make_valid) -> bytes:
    d = json.loads(make_valid(rng))
    keys = list(d)
    for _ in range(rng.randint(1, 3)):
        k = rng.randrange(5)
        key = rng.choice(keys)
        if k <= 2:
            d[key] = rng.choice(EDGE)
        elif k == 3:
            d.pop(key, None)
        else:
            d[rng.choice(["x", "V", "", "\ud800", key + "_"])] = rng.choice(EDGE)
    data = json.dumps(d, allow_nan=True, ensure_ascii=rng.random() < 0.5).encode("utf-8", "surrogatepass")
    if rng.random() < 0.1:
        data = data[:-1] + b',"' + rng.choice(keys).encode() + b'":1}'
    return data


# --- checks ----------------------------------------------------------------------------------


def check_pose(payload: bytes) -> str:
    """'' for an accepted payload, else the reason it was refused; raises AssertionError on a bug."""
    try:
        got = cdr.decode_pose_values(payload)
    except DecodeError as e:
        assert fz.ref_pose(payload) is None, f"valid payload refused ({e}): {payload[:80].hex()}"
        return fz.reason(e)
    ref = fz.ref_pose(payload)
    assert ref is not None, f"invalid payload accepted: {payload[:80].hex()}"
    assert got[:3] == ref[:3] and all(abs(a - b) < 1e-12 for a, b in zip(got[3], ref[3], strict=True))
    return ""


def _peer_state_outcome(decode, payload: bytes) -> tuple:
    try:
        v = decode(payload)
    except DecodeError as e:
        return ("error", str(e))
    return (
        "ok",
        repr([x.hex() if type(x) is float else [y.hex() for y in x] if type(x) is list else x for x in v]),
    )


def check_state(payload: bytes) -> str:
    # the peer state's own-layout fast path decides as the full decoder does (same bits or error)
    assert _peer_state_outcome(wire.decode_peer_state, payload) == _peer_state_outcome(
        wire._decoded_peer_state, payload
    ), f"decode_peer_state differs from the full decoder: {payload[:200]!r}"
    try:
        got = wire.decode_state(payload)
    except DecodeError as e:
        assert fz.ref_state(payload) is None, f"valid state refused ({e}): {payload[:200]!r}"
        return fz.reason(e)
    ref = fz.ref_state(payload)
    assert ref is not None, f"invalid state accepted: {payload[:200]!r}"
    assert fz.same_state(got, ref)
    again = wire.encode_state(got)
    assert fz.same_state(wire.decode_state(again), json.loads(again))
    return ""


def check_command(payload: bytes) -> str:
    try:
        got = wire.decode_command(payload)
    except DecodeError as e:
        assert fz.ref_command(payload) is None, f"valid command refused ({e}): {payload[:200]!r}"
        return fz.reason(e)
    ref = fz.ref_command(payload)
    assert ref is not None, f"invalid command accepted: {payload[:200]!r}"
    assert got == wire.Command(ref["command"], ref["seq"], float(ref["stamp_s"]), ref["sender"])
    assert wire.decode_command(wire.encode_command(got)) == got
    return ""


DECODERS = {
    "pose": ("CDR PoseStamped", check_pose, fz.pose_seeds, valid_pose, structured_pose, []),
    "state": ("VehicleState", check_state, fz.state_seeds, valid_state, None, fz.JSON_TOKENS),
    "command": ("Command", check_command, fz.command_seeds, valid_command, None, fz.JSON_TOKENS),
}


def fuzz_decoder(key: str, n: int, seed: int) -> tuple[dict, list[str]]:
    title, check, seeds, make_valid, structured, tokens = DECODERS[key]
    rng = random.Random(seed)
    mut = fz.Mutator(rng, seeds(), tokens)
    if structured is None:

        def structured(r, make_valid=make_valid):
            return structured_json(r, make_valid)

    kinds = Counter()
    reasons = Counter()
    bugs: list[str] = []
    accepted = 0
    worst_s = 0.0
    t_all = time.perf_counter()
    signal.signal(signal.SIGALRM, _alarm)
    i = 0
    while i < n:
        signal.alarm(20)
        try:
            for _ in range(min(1000, n - i)):
                r = rng.random()
                if r < 0.5:
                    kind, data = "mutated", mut.mutate()
                elif r < 0.75:
                    kind, data = "structured", structured(rng)
                elif r < 0.85:
                    kind, data = "random bytes", rng.randbytes(rng.randrange(400))
                else:
                    kind, data = "valid", make_valid(rng)
                kinds[kind] += 1
                t0 = time.perf_counter()
                try:
                    why = check(data)
                except AssertionError as e:
                    bugs.append(f"{kind}: {e}")
                    why = "BUG"
                except Exception as e:  # a decoder raised something else than DecodeError
                    bugs.append(f"{kind}: {type(e).__name__}: {e} on {data[:120]!r}")
                    why = "BUG"
                worst_s = max(worst_s, time.perf_counter() - t0)
                if kind == "valid" and why:
                    bugs.append(f"a fresh valid message was refused ({why}): {data[:120]!r}")
                if why:
                    reasons[why] += 1
                else:
                    accepted += 1
                i += 1
        except Hang:
            bugs.append(f"hang: a batch of inputs ran past 20 s at input {i}")
            break
        finally:
            signal.alarm(0)
    total_s = time.perf_counter() - t_all
    return (
        {
            "decoder": title,
            "inputs": i,
            "by_kind": dict(kinds),
            "accepted": accepted,
            "rejected": sum(reasons.values()),
            "rejected_by_reason": dict(reasons.most_common()),
            "worst_input_ms": 1e3 * worst_s,
            "mean_input_us": 1e6 * total_s / max(i, 1),
        },
        bugs,
    )


# --- MAVLink ---------------------------------------------------------------------------------


def fuzz_mavlink(frames: int, seed: int) -> tuple[list[dict], list[str]]:
    from pymavlink.dialects.v20 import common as mav

    from flightd.io.bus import Bus
    from sim.cli import SimProcess
    from sim.mavlink_endpoint import BAD_FRAME_REASONS
    from tests.helpers import free_tcp_port, free_udp_port, zenoh_peer_config
    from tests.test_sim_pymavlink import MavClient

    flavours = ["px4", "ardupilot"]
    remote = [free_udp_port() for _ in flavours]
    local = [free_udp_port() for _ in flavours]
    zport = free_tcp_port()
    cfg = {
        "vehicles": [
            {
                "flavour": f,
                "start_enu_m": [3.0 * i, 0.0, 0.0],
                "mavlink_port": remote[i],
                "mavlink_local_port": local[i],
            }
            for i, f in enumerate(flavours)
        ],
        "zenoh": {"listen": [f"tcp/127.0.0.1:{zport}"]},
        "mocap": {"enabled": False},
        "status": {"rate_hz": 10.0},
    }
    results, bugs = [], []
    with tempfile.TemporaryDirectory(prefix="fuzz_mavlink_") as tmp:
        sim = SimProcess(cfg, tmp).start()
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            with Bus.open(zenoh_peer_config(None, [zport])) as bus:
                status = bus.subscribe_latest("sim/status")
                for index, flavour in enumerate(flavours):
                    client = MavClient(f"udpin:127.0.0.1:{remote[index]}", target=index + 1)
                    try:

                        def vehicle(index=index):
                            s = status.latest()
                            return None if s is None else json.loads(s[1])["vehicles"][index]

                        client.wait(
                            lambda c, v=vehicle: v() is not None and "HEARTBEAT" in c.latest, 15.0, "status"
                        )
                        camp = fz.MavlinkCampaign(random.Random(seed + index), sysid=250, target=index + 1)
                        exact = camp.exact(frames // 2 // 12)
                        garbage = camp.garbage(frames - len(exact))
                        before = vehicle()
                        t0 = time.monotonic()
                        _send_paced(raw, ("127.0.0.1", local[index]), exact, vehicle, client)
                        mid = _settled(client, vehicle, before["link"]["datagrams_in"] + len(exact))
                        mismatches = []
                        for (where, name), n in camp.expected.items():
                            got = mid[where][name] - before[where][name]
                            if got != n:
                                mismatches.append(f"{where}.{name}: {got} counted, {n} sent")
                        _send_paced(raw, ("127.0.0.1", local[index]), garbage, vehicle, client)
                        end = _settled(client, vehicle, mid["link"]["datagrams_in"] + len(garbage))
                        wall_s = time.monotonic() - t0
                        n_hb = client.counts.get("HEARTBEAT", 0)
                        client.pump(2.2)
                        heartbeats = client.counts.get("HEARTBEAT", 0) - n_hb
                        answered = client.command(
                            mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
                        )
                    finally:
                        client.close()
                    checks = {
                        "exact counts match": not mismatches,
                        "no handler raised": end["link"]["handler_errors"] == 0,
                        "bad_frames = sum of its reasons": end["link"]["bad_frames"]
                        == sum(end["link"][r] for r in BAD_FRAME_REASONS),
                        "disarmed, landed, not crashed": not end["armed"]
                        and end["landed"]
                        and not end["crashed"],
                        "did not move": math.dist(end["p_enu_m"], before["p_enu_m"]) < 0.01,
                        "heartbeats after (>= 2 in 2.2 s)": heartbeats >= 2,
                        "a valid request answered": answered == mav.MAV_RESULT_ACCEPTED,
                        "simulator alive": sim.alive(),
                    }
                    bugs += [f"{flavour}: {m}" for m in mismatches]
                    bugs += [f"{flavour}: check failed: {k}" for k, ok in checks.items() if not ok]
                    delta = {
                        where: {
                            k: end[where][k] - before[where][k]
                            for k in end[where]
                            if end[where][k] != before[where][k]
                        }
                        for where in ("link", "counters")
                    }
                    results.append(
                        {
                            "flavour": flavour,
                            "datagrams": len(exact) + len(garbage),
                            "sent_by_category": camp.sent_by_category,
                            "wall_s": wall_s,
                            "counted": delta,
                            "unsupported_command_ids": len(end.get("unsupported_commands", {})),
                            "checks": checks,
                        }
                    )
        finally:
            raw.close()
            rc = sim.stop()
            if rc != 0:
                bugs.append(f"simulator exited with {rc}")
    return results, bugs


def _send_paced(raw, dest, datagrams, vehicle, client, chunk: int = 40) -> None:
    base = vehicle()["link"]["datagrams_in"]
    for i in range(0, len(datagrams), chunk):
        for d in datagrams[i : i + chunk]:
            raw.sendto(d, dest)
        n = base + min(i + chunk, len(datagrams))
        client.wait(lambda c, n=n: vehicle()["link"]["datagrams_in"] >= n, 10.0, "delivery")


def _settled(client, vehicle, n_datagrams: int) -> dict:
    first = client.wait(
        lambda c: (v := vehicle())["link"]["datagrams_in"] >= n_datagrams and v, 10.0, "delivery"
    )
    return client.wait(lambda c: (v := vehicle()) is not first and v, 3.0, "a later status")


# --- atheris -----------------------------------------------------------------------------------


def run_atheris(decoder: str, argv: list[str]) -> None:
    import atheris

    with atheris.instrument_imports(include=["flightd.io.cdr", "flightd.io.wire"]):
        import flightd.io.cdr
        import flightd.io.wire  # noqa: F401
    _, check, seeds, *_ = DECODERS[decoder]
    corpus = tempfile.mkdtemp(prefix=f"fuzz_{decoder}_")
    for i, s in enumerate(seeds()):
        with open(os.path.join(corpus, f"seed{i}"), "wb") as f:
            f.write(s)
    atheris.Setup([sys.argv[0], corpus, "-max_len=4096", *argv], lambda data: check(bytes(data)))
    atheris.Fuzz()


# --- main --------------------------------------------------------------------------------------


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--inputs", type=int, default=100_000, help="inputs per decoder")
    ap.add_argument("--frames", type=int, default=10_000, help="MAVLink datagrams per autopilot flavour")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-mavlink", action="store_true")
    ap.add_argument("--engine", choices=("builtin", "atheris"), default="builtin")
    ap.add_argument("--decoder", choices=sorted(DECODERS), default="pose", help="atheris: which decoder")
    args, rest = ap.parse_known_args()
    if args.engine == "atheris":
        run_atheris(args.decoder, [a for a in rest if a != "--"])
        return 0
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
        f"Python {platform.python_version()}"
    )
    print(f"load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; seed {args.seed}")
    bugs: list[str] = []
    for key in DECODERS:
        res, b = fuzz_decoder(key, args.inputs, args.seed)
        bugs += [f"{res['decoder']}: {x}" for x in b]
        print(f"\n== {res['decoder']}: {res['inputs']} inputs {res['by_kind']}")
        print(f"   accepted {res['accepted']}, rejected {res['rejected']}, bugs {len(b)}")
        print(
            f"   slowest check {res['worst_input_ms']:.2f} ms (decode + reference + round trip), "
            f"mean {res['mean_input_us']:.1f} us per input with its generation"
        )
        for why, n in res["rejected_by_reason"].items():
            print(f"   {n:8d}  {why}")
    if not args.no_mavlink:
        results, b = fuzz_mavlink(args.frames, args.seed)
        bugs += b
        for r in results:
            print(
                f"\n== MAVLink to the simulated {r['flavour']}: {r['datagrams']} datagrams "
                f"in {r['wall_s']:.1f} s"
            )
            for cat, n in sorted(r["sent_by_category"].items()):
                print(f"   sent {n:6d}  {cat}")
            for where in ("link", "counters"):
                print(f"   {where}: " + ", ".join(f"{k} {v}" for k, v in sorted(r["counted"][where].items())))
            print(f"   distinct unsupported command ids answered: {r['unsupported_command_ids']}")
            print(
                "   checks: " + ", ".join(f"{k}: {'ok' if ok else 'FAILED'}" for k, ok in r["checks"].items())
            )
    print(f"\nbugs: {len(bugs)}")
    for b in bugs[:50]:
        print("  " + b)
    return 1 if bugs else 0


if __name__ == "__main__":
    sys.exit(main())
