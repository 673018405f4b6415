"""CPU of one daemon's MAVSDK link on PX4's onboard stream set, with and without the daemon's
interval requests: ``python benchmarks/bench_link_streams.py [--window-s 10] [--reps 3]``.

Starts the simulator (no daemon) with one PX4 vehicle streaming ``telemetry_preset:
px4-onboard``, then, in this process, an :class:`flightd.io.autopilot.AutopilotLink` (MAVSDK,
the telemetry subscriptions and the HEARTBEAT callback the daemon makes) on it, and measures
this process's CPU (``time.process_time``: libmavsdk's threads, the callbacks, an idle event
loop) over ``--window-s`` once every interval request has its answer. Three cases, alternated:
``refused`` (the simulator denies every SET_MESSAGE_INTERVAL, so the link receives PX4's whole
set, as on an autopilot that keeps its rates), ``before`` (the requests of the daemon before it
turned off the whole unread set: the four rates it reads, ATTITUDE and LOCAL_POSITION_NED off)
and ``asked`` (today's requests: the four streams it reads, the HEARTBEAT and the
HOME_POSITION remain). Runs on the caller's thread; the simulator is a separate process.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightd.io.autopilot import MSG_ID_ATTITUDE, MSG_ID_LOCAL_POSITION_NED, STREAM_RATES_HZ, AutopilotLink
from sim.scenario.stack import Stack

#: the streams the daemon turned off before the whole unread set (``before``)
BEFORE_OFF = (MSG_ID_ATTITUDE, MSG_ID_LOCAL_POSITION_NED)


class _BeforeLink(AutopilotLink):
    """The link asking what the daemon asked before: its four rates, two streams off."""

    def set_stream_rates(self, rates_hz):
        super().set_stream_rates({m: hz for m, hz in rates_hz.items() if hz is not None or m in BEFORE_OFF})


async def _measure(url: str, sysid: int, window_s: float, case: str) -> float:
    link = (_BeforeLink if case == "before" else AutopilotLink)(url, sysid, "px4")
    n_asked = (
        len(STREAM_RATES_HZ)
        if case != "before"
        else sum(hz is not None or m in BEFORE_OFF for m, hz in STREAM_RATES_HZ.items())
    )
    try:
        if not await link.connect(timeout_s=20.0):
            raise RuntimeError("no autopilot found")
        end = time.monotonic() + 15.0
        while len(link.stream_results) < n_asked:
            if time.monotonic() > end:
                raise RuntimeError(f"unanswered interval requests: {link.stream_results}")
            await asyncio.sleep(0.05)
        await asyncio.sleep(1.0)  # the rates settle
        c0, w0 = time.process_time(), time.monotonic()
        await asyncio.sleep(window_s)
        return (time.process_time() - c0) / (time.monotonic() - w0)
    finally:
        await link.close()


def run_one(case: str, window_s: float, workdir: Path) -> float:
    veh = {"flavour": "px4", "start_enu_m": [1.0, 0.0, 0.0], "telemetry_preset": "px4-onboard"}
    with Stack(str(workdir / case), [veh]) as stack:
        stack.start(daemons=False)
        sysid = stack.sysids[0]
        if case == "refused":
            stack.sim_command(sysid, {"refuse": {"intervals": True}})
            stack.wait(
                lambda: (v := stack.sim_vehicle(sysid)) and v["refuse"]["intervals"],
                10,
                "sim refuses intervals",
            )
        return asyncio.run(_measure(f"udpin://127.0.0.1:{stack.mav_ports[0]}", sysid, window_s, case))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--window-s", type=float, default=10.0)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    got: dict[str, list[float]] = {"refused": [], "before": [], "asked": []}
    with tempfile.TemporaryDirectory() as d:
        for _ in range(args.reps):
            for case in got:
                got[case].append(run_one(case, args.window_s, Path(d)))
                print(f"{case}: {got[case][-1]:.4f} of a core", flush=True)
    for case, xs in got.items():
        print(
            f"{case:>8}: median {statistics.median(xs):.4f} of a core ({', '.join(f'{x:.4f}' for x in xs)})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
