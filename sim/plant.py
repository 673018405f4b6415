"""The realistic plant: an autopilot's own inner loop, its mixer, four lagging motors, rotor
drag and the rigid body, stepped together at the physics rate on the simulator's loop thread.

``InnerLoopPlant.step`` takes what the autopilot's guidance decided (a desired attitude, ENU/FLU
``[w, x, y, z]``, and a collective thrust as the 0..1 linearised command) and advances the
vehicle's :class:`sim.dynamics.RigidBodyState` by one step (RK4, eq. 1, with the motors' thrust
and torques and the drag as an external force held over the step). It is the reference.
:class:`CompiledPlant` is the same step, the same arithmetic in the same order, in the optional
compiled extension (``sim/_inner_c.c``, built by ``setup.py``): :class:`sim.vehicle.SimVehicle`
uses it where the extension is built, the reference where it is not. Pure: no I/O.
"""

from __future__ import annotations

import numpy as np

from sim.actuators import MIX_FACTORS, QuadMotors, curve_inverse, mix, rotor_drag_force_n
from sim.airframe import Airframe
from sim.batch import _inner_c, ardupilot_consts, px4_consts
from sim.dynamics import RigidBodyState, StepInfo, rk4_inplace

#: whether :class:`CompiledPlant` is available in this install
COMPILED_PLANT = _inner_c is not None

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


class CompiledPlant:
    """:meth:`InnerLoopPlant.step` of one vehicle as :class:`sim.vehicle.SimVehicle` calls it,
    one step per call, in the compiled ``sim/_inner_c.c`` (``plant_step``): the same arithmetic
    in the same order, so the two agree to floating-point round-off.

    ``plant`` keeps the configuration (gains, the autopilot's thrust-curve parameter: a
    PARAM_SET reaches it through :meth:`InnerLoopPlant.configure`, which marks this object
    dirty); this object keeps every state in :attr:`x` (float64, the 13 rigid-body values
    ``p, v, q, Ω`` first, then the inner loop's, mixer's and motors' states), and ``plant``'s own
    state fields are not advanced. Raises RuntimeError when the extension is not built
    (:data:`COMPILED_PLANT`).
    """

    def __init__(self, plant: InnerLoopPlant, ground_z_m: float = 0.0):
        if _inner_c is None:
            raise RuntimeError("the compiled plant step (sim/_inner_c.c) is not built in this install")
        self.plant = plant
        self.ground_z_m = float(ground_z_m)
        px4 = plant.name == "px4"
        self._flavour = _inner_c.FLAVOUR_PX4 if px4 else _inner_c.FLAVOUR_AP
        self._int = _inner_c.PX4_INT if px4 else _inner_c.AP_INT
        self._motors = _inner_c.PX4_MOTORS if px4 else _inner_c.AP_MOTORS
        self.x = np.zeros(_inner_c.PX4_STATE if px4 else _inner_c.AP_STATE)
        self.x[6] = 1.0
        #: written by each step: on_ground, touchdown, touchdown speed [m/s], thrust [N],
        #: torque (3) [N m, FLU]
        self.out = np.zeros(7)
        self._step = _inner_c.plant_step
        self.dirty = True
        plant.batch = self

    def configure(self) -> None:
        """Re-read the gains and the thrust-curve parameter from :attr:`plant`; the rate
        integrators are clamped to the new limits, as the inner loops' own ``configure`` does."""
        p = self.plant
        make = px4_consts if self._flavour == _inner_c.FLAVOUR_PX4 else ardupilot_consts
        self.consts = make(p.af, p.inner, p.curve_fac, self.ground_z_m)
        rate = p.inner.rate
        lims = rate.int_lim if self._flavour == _inner_c.FLAVOUR_PX4 else rate.imax
        x, i0 = self.x, self._int
        for i, lim in enumerate(lims):
            x[i0 + i] = min(lim, max(-lim, float(x[i0 + i])))
        self.dirty = False

    def spinning(self) -> bool:
        """Any motor still producing thrust."""
        m = self._motors
        return any(g > 0.0 for g in self.x[m : m + 4].tolist())

    def step(
        self, q_d, thrust_norm: float, dt_s: float, ext_force_n: np.ndarray, on_ground: bool
    ) -> list[float]:
        """One physics step of :attr:`x` (in place). ``q_d`` (4,) desired attitude or None for
        motors off; ``ext_force_n`` (3,) float64 [N, ENU], not felt while ``on_ground`` (the
        contact after the previous step). Returns :attr:`out` as a list."""
        if self.dirty:
            self.configure()
        if q_d is not None and not (
            type(q_d) is np.ndarray and q_d.dtype == np.float64 and q_d.flags.c_contiguous
        ):
            q_d = np.ascontiguousarray(q_d, dtype=float)
        self._step(
            self._flavour,
            self.x,
            q_d,
            float(thrust_norm),
            ext_force_n,
            self.consts,
            dt_s,
            on_ground,
            self.out,
        )
        return self.out.tolist()
