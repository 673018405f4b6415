"""The supervisor's executor on a real event loop, against a recording port (no vehicle).

The port stands in for the daemon's side of :class:`flightd.vehicle.mission_exec.MissionPort`
(its gate, link and outputs); the MAVSDK link itself is exercised by the full-stack tests.
"""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from flightd.control import link_loss
from flightd.io.autopilot import AutopilotError
from flightd.vehicle import mission as ms
from flightd.vehicle import mission_exec as mx
from flightd.vehicle import supervisor as sv


class Port:
    """A vehicle on the ground that arms when told; records every call in order."""

    def __init__(self, refuse_arm: int = 0, link_loss_refusal: Exception | None = None):
        self.calls: list[tuple] = []
        self.state = ms.CONNECT
        self.armed = False
        self.refuse_arm = refuse_arm
        self.commands: list[str] = []
        self.shutdown = False
        self.errors: list[str] = []
        self.link_loss_refusal = link_loss_refusal

    # reads
    def connected(self):
        return True

    def telemetry(self):
        return mx.Telemetry(self.armed, False, True, False, "HOLD", heartbeat_s=time.monotonic())

    def track_ages_s(self, now_s):
        return 0.01, 0.01

    def own_position_m(self):
        return (0.0, 0.0, 0.02)

    def fence_violation(self, p_m):
        return ""

    def link_counters(self):
        return 100, 0

    def offboard_plugin_active(self):
        return False

    def control_status(self):
        return False, False

    def failsafe_reason(self):
        return None

    def loop_stalled(self, now_s):
        return False

    def control_died(self):
        return False

    def peer_lost(self, now_s):
        return False

    def shutdown_requested(self):
        return self.shutdown

    def take_command(self):
        return self.commands.pop(0) if self.commands else None

    def mocap_fault(self):
        return "", False

    # writes
    def start_commanding(self):
        self.calls.append(("start_commanding",))

    def stop_commanding(self):
        self.calls.append(("stop_commanding",))

    def trip_failsafe(self, reason, action):
        self.calls.append(("trip_failsafe", reason, action))

    def clear_failsafe(self):
        self.calls.append(("clear_failsafe",))

    def release_control(self, reason):
        self.calls.append(("release_control", reason))

    def set_phase(self, phase, ground_z_m):
        if phase == "broken":
            raise RuntimeError("no such phase")
        self.calls.append(("set_phase", phase, ground_z_m))

    async def arm(self):
        self.calls.append(("arm",))
        await asyncio.sleep(0.01)
        if self.refuse_arm > 0:
            self.refuse_arm -= 1
            raise AutopilotError("arm failed: COMMAND_DENIED")
        self.armed = True

    async def disarm(self):
        self.calls.append(("disarm",))
        self.armed = False

    async def start_offboard(self):
        raise RuntimeError("plugin gone")

    async def stop_offboard(self):
        await asyncio.sleep(10)  # never answers in these tests

    async def read_offboard_loss(self):
        self.calls.append(("read_offboard_loss",))
        if self.link_loss_refusal is not None:
            raise self.link_loss_refusal
        return "COM_OF_LOSS_T = 1 s: drift up to 4.4 m <= 5 m, then land mode"

    def enter(self, state, reason):
        self.calls.append(("enter", state, reason))
        self.state = state

    def error(self, text):
        self.errors.append(text)

    def rotate_flight_log(self):
        self.calls.append(("rotate_flight_log",))

    def accept_mocap(self):
        self.calls.append(("accept_mocap",))


async def _poll(pred) -> None:
    while not pred():
        await asyncio.sleep(0.005)


async def _run_until(runner, pred, timeout_s=5.0):
    task = asyncio.create_task(runner.run())
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not pred() and asyncio.get_running_loop().time() < deadline and not task.done():
        await asyncio.sleep(0.005)
    return task


def test_arm_refused_retried_then_armed_and_shutdown_exits():
    async def go():
        port = Port(refuse_arm=1)
        params = sv.SupervisorParams(arm_retry_backoff_s=0.05)
        runner = mx.MissionRunner(port, params, period_s=0.01)
        task = await _run_until(runner, lambda: port.state == ms.READY)
        port.commands.append("start")
        await asyncio.wait_for(_poll(lambda: port.state == ms.WARMUP or task.done()), 5.0)
        assert port.state == ms.WARMUP, (port.calls, port.errors)
        assert port.errors == ["arm failed: COMMAND_DENIED"]
        assert [c[0] for c in port.calls].count("arm") == 2
        i_rot = port.calls.index(("rotate_flight_log",))
        assert port.calls[i_rot + 1] == ("clear_failsafe",)
        assert port.calls[i_rot + 2] == ("set_phase", "idle", 0.02)
        assert ("start_commanding",) in port.calls
        port.shutdown = True
        await asyncio.wait_for(task, 5.0)  # warm-up on the ground: disarm, landed, exit
        assert port.state == ms.SHUTDOWN and not port.armed
        assert ("disarm",) in port.calls

    asyncio.run(go())


LONG_T = "offboard-loss check: COM_OF_LOSS_T = 30 s lets the vehicle drift up to 3000.0 m"


@pytest.mark.parametrize(
    ("refusal", "reason"),
    [
        (link_loss.LinkLossUnsafe(LONG_T, "COM_OF_LOSS_T", 30.0, 3000.0, 5.0), LONG_T),
        (
            AutopilotError("COM_OF_LOSS_T could not be read: NO_SYSTEM"),
            "offboard-loss check: COM_OF_LOSS_T could not be read: NO_SYSTEM",
        ),
    ],
)
def test_an_offboard_loss_refusal_keeps_the_mission_on_the_ground(refusal, reason):
    """The check refuses: the reason is reported as a pre-flight problem, ``start`` is refused
    and nothing is armed; the check is read again after ``link_loss_recheck_s``."""

    async def go():
        port = Port(link_loss_refusal=refusal)
        params = sv.SupervisorParams(preflight_report_s=0.05, link_loss_recheck_s=0.2)
        runner = mx.MissionRunner(port, params, period_s=0.01)
        task = await _run_until(runner, lambda: any(reason in e for e in port.errors))
        assert port.state == ms.PREFLIGHT, (port.calls, port.errors)
        assert f"pre-flight: {reason}" in port.errors
        port.commands.append("start")
        await asyncio.wait_for(_poll(lambda: any("start ignored" in e for e in port.errors)), 5.0)
        await asyncio.wait_for(_poll(lambda: port.calls.count(("read_offboard_loss",)) >= 2), 5.0)
        assert ("arm",) not in port.calls and port.state == ms.PREFLIGHT
        # fixed on the autopilot: the next read passes and the vehicle becomes ready
        port.link_loss_refusal = None
        await asyncio.wait_for(_poll(lambda: port.state == ms.READY), 5.0)
        port.shutdown = True
        await asyncio.wait_for(task, 5.0)

    asyncio.run(go())


def test_a_failing_action_is_reported_and_the_rest_still_runs():
    async def go():
        port = Port()
        runner = mx.MissionRunner(port, sv.SupervisorParams())
        done = runner.execute(
            (
                sv.Action(sv.SET_PHASE, phase="broken"),
                sv.Action(sv.EXIT),
                sv.Action(sv.ENTER, state=ms.WAIT_MOCAP, text="why"),
            )
        )
        assert done and port.calls == [("enter", ms.WAIT_MOCAP, "why")]
        assert port.errors == ["set_phase failed: RuntimeError: no such phase"]
        # an async action that raises something else than AutopilotError comes back as refused
        runner.execute((sv.Action(sv.START_OFFBOARD, seq=7),))
        for _ in range(100):
            if runner._results:
                break
            await asyncio.sleep(0.005)
        assert runner._results == [
            sv.Result(7, sv.START_OFFBOARD, False, "start_offboard failed: RuntimeError: plugin gone")
        ]

    asyncio.run(go())


def test_exit_cancels_commands_still_outstanding():
    async def go():
        port = Port()
        runner = mx.MissionRunner(port, sv.SupervisorParams(), period_s=0.01)
        runner.execute((sv.Action(sv.STOP_OFFBOARD, seq=3),))
        assert len(runner._tasks) == 1
        port.shutdown = True  # CONNECT -> SHUTDOWN: waits for the stop (no answer) ...
        runner.state = sv.State(
            mission=ms.READY, pending=(sv.Pending(sv.STOP_OFFBOARD, 3, time.monotonic()),)
        )
        task = await _run_until(runner, lambda: port.state == ms.SHUTDOWN)
        assert port.state == ms.SHUTDOWN and not task.done()
        task.cancel()  # ... the daemon's own exit (stop_event) ends it: no task left behind
        await asyncio.gather(task, return_exceptions=True)
        assert not runner._tasks

    asyncio.run(go())


def _publisher(rate_hz: float = 100.0):
    """A state publisher used only for its periodic-job slot (nothing is published)."""
    from types import SimpleNamespace

    from flightd.vehicle.outputs import StatePublisher

    cfg = SimpleNamespace(vehicle_id=1, state_publish_rate_hz=rate_hz)
    return StatePublisher(cfg, None, control=None, gate=None, inputs=None, status=lambda: None)


async def _drive(pub, until, timeout_s=5.0) -> None:
    """Call the publisher's jobs once per period (what its loop does in every slot)."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not until() and asyncio.get_running_loop().time() < deadline:
        pub._run_jobs()
        await asyncio.sleep(pub.period_s)


def test_steps_in_the_state_publishers_slot_run_the_same_mission_and_end_with_it():
    """With ``add_job`` the runner takes one step per slot of the publisher (no wake-up of its
    own): the mission goes the same way, an exit ends run() and drops the job."""

    async def go():
        port = Port()
        pub = _publisher()
        runner = mx.MissionRunner(port, sv.SupervisorParams(), period_s=pub.period_s)
        task = asyncio.create_task(runner.run(pub.add_job))
        await _drive(pub, lambda: port.state == ms.READY)
        assert port.state == ms.READY and len(pub._jobs) == 1, (port.calls, port.errors)
        port.commands.append("start")
        await _drive(pub, lambda: port.state == ms.WARMUP)
        assert port.state == ms.WARMUP and ("start_commanding",) in port.calls
        port.shutdown = True
        await _drive(pub, task.done)
        await asyncio.wait_for(task, 1.0)
        assert port.state == ms.SHUTDOWN and not port.armed and pub._jobs == []

    asyncio.run(go())


def test_a_step_that_raises_in_the_slot_ends_run_with_it_and_a_cancel_drops_the_job():
    class Broken(Port):
        def telemetry(self):
            raise RuntimeError("telemetry gone")

    async def go():
        pub = _publisher()
        runner = mx.MissionRunner(Broken(), sv.SupervisorParams(), period_s=pub.period_s)
        task = asyncio.create_task(runner.run(pub.add_job))
        await _drive(pub, task.done)
        with pytest.raises(RuntimeError, match="telemetry gone"):
            await task
        assert pub._jobs == []
        # cancelled (the daemon stops): the job is dropped at the next slot, no step runs
        port = Port()
        runner = mx.MissionRunner(port, sv.SupervisorParams(), period_s=pub.period_s)
        task = asyncio.create_task(runner.run(pub.add_job))
        await _drive(pub, lambda: port.calls)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        n = len(port.calls)
        pub._run_jobs()
        assert pub._jobs == [] and len(port.calls) == n

    asyncio.run(go())


class _CountingPublisher:
    """A state publisher whose slots only record when they ran (the real ``run`` drives them)."""

    def __new__(cls, quiet=None, rate_hz: float = 100.0):
        from types import SimpleNamespace

        from flightd.vehicle.outputs import StatePublisher

        class P(StatePublisher):
            def slot(self, publisher):
                self.slots.append(time.monotonic())  # a slot logs its errors: never raises

        cfg = SimpleNamespace(vehicle_id=1, state_publish_rate_hz=rate_hz)
        pub = P(cfg, None, control=SimpleNamespace(quiet_slot_s=quiet), gate=None, inputs=None, status=None)
        pub.slots = []
        return pub


def test_publisher_runs_one_slot_per_period_until_the_stop():
    """run(): the first slot at once, then one per period at the instant ``quiet_slot_s`` names,
    the stop seen at the next slot, and no slot after it."""

    async def go():
        stop = threading.Event()
        pub = _CountingPublisher(quiet=lambda t: t + 0.002)
        t0 = time.monotonic()
        task = asyncio.create_task(pub.run(None, stop))
        await asyncio.sleep(0)
        assert len(pub.slots) == 1 and pub.slots[0] - t0 < 0.05  # at once
        deadline = time.monotonic() + 5.0
        while len(pub.slots) < 10 and time.monotonic() < deadline:
            await asyncio.sleep(0.005)
        stop.set()
        await asyncio.wait_for(task, 1.0)
        gaps = [b - a for a, b in zip(pub.slots, pub.slots[1:], strict=False)]
        assert len(pub.slots) >= 10 and min(gaps) >= 0.012 - 1e-3, gaps  # 10 ms + 2 ms quiet
        n = len(pub.slots)
        await asyncio.sleep(0.05)
        assert len(pub.slots) == n

    asyncio.run(go())


def test_publisher_run_cancelled_or_failing_leaves_no_slot_behind():
    async def go():
        stop = threading.Event()
        pub = _CountingPublisher()
        task = asyncio.create_task(pub.run(None, stop))
        deadline = time.monotonic() + 5.0
        while len(pub.slots) < 3 and time.monotonic() < deadline:
            await asyncio.sleep(0.005)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        assert task.cancelled()
        n = len(pub.slots)
        await asyncio.sleep(0.05)
        assert len(pub.slots) == n  # the next slot was cancelled with it

        def broken(t):
            raise RuntimeError("no tick instant")

        pub = _CountingPublisher(quiet=broken)
        task = asyncio.create_task(pub.run(None, threading.Event()))
        with pytest.raises(RuntimeError, match="no tick instant"):
            await asyncio.wait_for(task, 1.0)
        assert len(pub.slots) == 1

    asyncio.run(go())
