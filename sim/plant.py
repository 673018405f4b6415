"""The realistic plant: an autopilot's own inner loop, its mixer, four lagging motors, rotor
drag and the rigid body, stepped together at the physics rate on the simulator's loop thread.

``InnerLoopPlant.step`` takes what the autopilot's guidance decided (a desired attitude, ENU/FLU
``[w, x, y, z]``, and a collective thrust as the 0..1 linearised command) and advances the
vehicle's :class:`sim.dynamics.RigidBodyState` by one step (RK4, eq. 1, with the motors' thrust
and torques and the drag as an external force held over the step). Pure: no I/O.
"""

from __future__ import annotations

from sim.actuators import MIX_FACTORS, QuadMotors, curve_inverse, mix, rotor_drag_force_n
from sim.airframe import Airframe
from sim.dynamics import RigidBodyState, StepInfo, rk4_inplace

INNER_LOOPS = ("paper", "px4", "ardupilot")


def make_inner_loop(name: str, params=None):
    """The inner loop ``name`` ('px4' or 'ardupilot') reading its gains from ``params``."""
    if name == "px4":
        from sim.inner.px4 import Px4InnerLoop

        return Px4InnerLoop(params)
    if name == "ardupilot":
        from sim.inner.ardupilot import ArduPilotInnerLoop

        return ArduPilotInnerLoop(params)
    raise ValueError(f"unknown inner loop {name!r} (expected 'px4' or 'ardupilot')")


class InnerLoopPlant:
    """Inner loop + mixer + motors + drag + rigid body of one vehicle.

    ``curve_fac`` is the autopilot's thrust-curve parameter (THR_MDL_FAC / MOT_THST_EXPO) used to
    linearise the motor commands; the airframe's ``thrust_curve_fac`` is the motors' truth.
    """

    def __init__(self, af: Airframe, inner_loop: str, params=None, curve_fac: float | None = None):
        self.af = af
        self.inner = make_inner_loop(inner_loop, params)
        self.name = inner_loop
        self.factors = MIX_FACTORS[inner_loop]
        self.curve_fac = af.thrust_curve_fac if curve_fac is None else float(curve_fac)
        self.motors = QuadMotors(af)
        self.sat_pos = (False, False, False)
        self.sat_neg = (False, False, False)
        self.torque_norm = (0.0, 0.0, 0.0)
        self.motor_commands = [0.0, 0.0, 0.0, 0.0]
        self.thrust_n = 0.0
        self.torque_nm = (0.0, 0.0, 0.0)
        self._running = False
        #: the :class:`sim.batch_plant.BatchPlant` stepping this vehicle, if any (it keeps the
        #: states then; this object keeps the configuration)
        self.batch = None

    def configure(self, params, curve_fac: float | None = None) -> None:
        """New gains (a parameter was set); ``curve_fac`` the autopilot's thrust-curve parameter."""
        self.inner.configure(params)
        if curve_fac is not None:
            self.curve_fac = float(curve_fac)
        if self.batch is not None:
            self.batch.dirty = True

    def step(
        self,
        s: RigidBodyState,
        q_d,
        thrust_norm: float,
        dt_s: float,
        ext_force_n=(0.0, 0.0, 0.0),
        on_ground: bool = False,
        ground_z_m: float = 0.0,
    ) -> StepInfo:
        """One physics step of ``s`` (in place). ``q_d`` None = motors off (disarmed)."""
        y = [*s.p_m.tolist(), *s.v_m_s.tolist(), *s.q.tolist(), *s.omega_rad_s.tolist()]
        q = y[6:10]
        w = y[10:13]
        if q_d is None:
            if self._running:
                self.inner.reset(q)
                self._running = False
            cmds = None
            self.torque_norm = (0.0, 0.0, 0.0)
        else:
            if not self._running:
                self.inner.reset(q)
                self._running = True
            qd = q_d.tolist() if hasattr(q_d, "tolist") else list(q_d)
            u = self.inner.torque_norm(q, w, qd, dt_s, on_ground, self.sat_pos, self.sat_neg)
            self.torque_norm = u
            f, self.sat_pos, self.sat_neg = mix(thrust_norm, u, self.factors)
            fac = self.curve_fac
            cmds = [curve_inverse(x, fac) for x in f]
            self.motor_commands = cmds
        thrust_n, tau = self.motors.step(cmds, dt_s)
        self.thrust_n = thrust_n
        self.torque_nm = tau
        dx, dy, dz = rotor_drag_force_n(self.af, q, y[3:6])
        ext = (ext_force_n[0] + dx, ext_force_n[1] + dy, ext_force_n[2] + dz)
        on_g, touchdown, speed = rk4_inplace(y, thrust_n, tau, dt_s, self.af, ground_z_m, ext)
        s.p_m[:] = y[0:3]
        s.v_m_s[:] = y[3:6]
        s.q[:] = y[6:10]
        s.omega_rad_s[:] = y[10:13]
        return StepInfo(on_ground=on_g, touchdown_speed_m_s=speed, touchdown=touchdown)
