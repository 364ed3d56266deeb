"""Online data: what the solver takes from a state snapshot and the scenario each cycle.

x_0 (the measured state in ecu.layout order, clamped into the OCP's state box) and p (the
parameter vector of ecu.layout: Dugoff cornering stiffness, drive torque, mu, the reference
along the horizon, pre-braking). One implementation, written against numpy's names through an
`xp` namespace, runs two ways:
  - numpy (`online_data(..., xp=np)`): tests, tools, the runtime's first cycle;
  - CasADi symbols (`casadi_function`): ecu.codegen generates it into the solver library as
    the C function `online`, and the runtime calls that between the tick and the solve.
Why: in the ECU the numpy version ran on cold caches (the solver thread sleeps between
ticks and other tenants of the host evict the interpreter's state) and cost ~0.1 ms warm,
~0.5-0.8 ms cold on the path from the tick to the command; generated C is a few microseconds.

The measurement vector m (MEAS_FIELDS) is what the function reads: the snapshot, the
scenario, and the brake torques the ECU issued last cycle (the Tb_cal memory, planar only).
"""

from __future__ import annotations

import operator
from types import SimpleNamespace

import numpy as np

from dbc import limits
from dbc.contract import ScenarioInfo, VehicleState
from dbc.reference import lane_change_reference
from ecu import layout as L
from ecu.calibration import Vehicle
from ecu.dugoff import cornering_stiffness

# (name, width): the measurement vector m, in this order
MEAS_FIELDS = (("vx_mps", 1), ("vy_mps", 1), ("yaw_rate_radps", 1), ("yaw_rad", 1), ("x_m", 1), ("y_m", 1),
               ("road_wheel_angle_rad", 1), ("brake_torque_nm", 4), ("wheel_speed_radps", 4),
               ("ax_mps2", 1), ("ay_mps2", 1), ("drive_torque_nm", 1),
               ("mu_nominal", 1), ("speed_set_mps", 1), ("ref_amplitude_m", 1), ("ref_slope_per_m", 1),
               ("ref_inflection_x_m", 1), ("trigger_x_m", 1), ("prebrake_decel_mps2", 1), ("prebrake_start_x_m", 1),
               ("issued_brake_torque_nm", 4), ("issued_known", 1))
MEAS_OFFSET = {}
N_MEAS = 0
for _name, _width in MEAS_FIELDS:
    MEAS_OFFSET[_name] = (N_MEAS, _width)
    N_MEAS += _width
# one tuple per object, in MEAS_FIELDS order, with a single numpy write: this runs between the
# tick and the solve, where each Python/numpy step costs ~10x its warm time
_STATE_SCALARS_A = operator.attrgetter(*(n for n, _ in MEAS_FIELDS[:7]))
_STATE_SCALARS_B = operator.attrgetter(*(n for n, _ in MEAS_FIELDS[9:12]))
_SCENARIO_SCALARS = operator.attrgetter(*(n for n, _ in MEAS_FIELDS[12:20]))
_N_INPUTS = MEAS_OFFSET["issued_brake_torque_nm"][0]
_NO_ISSUE = (0.0, 0.0, 0.0, 0.0, 0.0)


def measurement(state: VehicleState, scenario: ScenarioInfo, issued_brake_nm=None, out: np.ndarray | None = None):
    """m for a snapshot, the scenario and the last issued brake torques (None: none issued yet)."""
    m = np.empty(N_MEAS) if out is None else out
    m[:_N_INPUTS] = (_STATE_SCALARS_A(state) + tuple(state.brake_torque_nm) + tuple(state.wheel_speed_radps)
                     + _STATE_SCALARS_B(state) + _SCENARIO_SCALARS(scenario))
    if issued_brake_nm is None:
        m[_N_INPUTS:] = _NO_ISSUE
    else:
        m[_N_INPUTS:N_MEAS - 1] = issued_brake_nm
        m[N_MEAS - 1] = 1.0
    return m


def _fields(m):
    return SimpleNamespace(**{name: m[i] if n == 1 else m[i:i + n] for name, (i, n) in MEAS_OFFSET.items()})


def prebrake_speed_weight(controller: str, tuning) -> float:
    """The weight on (vx - v_ref)^2 in the pre-braking window: the planar NMPC's, 0 for the bicycles."""
    return float(tuning.weights["vx_prebrake"]) if L.layout(controller).has_brakes else 0.0


def online_data(controller: str, veh: Vehicle, vx_weight: float, m, xp=np):
    """(x_0, p) of `controller` from the measurement vector m (numpy array or CasADi symbol)."""
    lay = L.layout(controller)
    s = _fields(m)
    # x_0: the measured state; brake torques in kN m, the commanded ones (Tb_cal) are the last
    # issued command, or the measured torques before any command went out
    parts = [s.vx_mps, s.vy_mps, s.yaw_rate_radps, s.yaw_rad, s.y_m, s.road_wheel_angle_rad]   # ecu.layout's order
    if lay.has_brakes:
        kn = L.TORQUE_SCALE_NM
        tmax = xp.asarray(np.array(limits.BRAKE_TORQUE_MAX_NM, float))
        tb_act = xp.clip(s.brake_torque_nm, 0.0, tmax)
        tb_cal = xp.where(s.issued_known > 0.5, xp.clip(s.issued_brake_torque_nm, 0.0, tmax), tb_act)
        parts += [tb_act / kn, tb_cal / kn]
    xlb, xub = lay.state_bounds()
    x0 = xp.clip(xp.concatenate([xp.atleast_1d(v) for v in parts]),
                 xp.asarray(xlb), xp.asarray(xub))
    # p, in ecu.layout's order
    vx = xp.maximum(s.vx_mps, limits.SPEED_MIN_MPS)
    mu = s.mu_nominal * veh.friction_scale       # the friction the identified car really reaches
    if controller == "lin-bicycle":
        c_alpha = xp.asarray(np.array((veh.c_alpha_front_npr,) * 2 + (veh.c_alpha_rear_npr,) * 2))
    else:
        c_alpha = cornering_stiffness(veh, mu, vx, s.vy_mps, s.yaw_rate_radps, s.road_wheel_angle_rad,
                                      s.wheel_speed_radps, s.ax_mps2, s.ay_mps2, bicycle=controller != "planar", xp=xp)
    xs = s.x_m + vx * L.TS * xp.asarray(np.arange(1, lay.N + 1, dtype=float))
    y, psi, r = lane_change_reference(xs, vx, s.ref_amplitude_m, s.ref_slope_per_m, s.ref_inflection_x_m, xp=xp)
    # pre-braking: v_ref(t) = v - a t, written in position (v^2 = v0^2 - 2 a s) so it is a pure
    # function of where the car is, like the lateral reference
    dist = xp.maximum(xs - s.prebrake_start_x_m, 0.0)
    vref = xp.sqrt(xp.maximum(s.speed_set_mps ** 2 - 2.0 * s.prebrake_decel_mps2 * dist, limits.SPEED_MIN_MPS ** 2))
    braking = s.prebrake_decel_mps2 > 0.0
    pre = xp.where(braking, xp.where(xs >= s.prebrake_start_x_m, xp.where(xs < s.trigger_x_m, 1.0, 0.0), 0.0), 0.0)
    vx_weight_here = vx_weight if lay.has_brakes else 0.0
    vx_ref = pre * vref + (1.0 - pre) * vx
    if lay.has_brakes:
        in_window = xp.where(braking, xp.where(s.x_m >= s.prebrake_start_x_m, xp.where(s.x_m < s.trigger_x_m, 1.0, 0.0),
                                                0.0), 0.0)
    else:
        in_window = 0.0 * vx
    p = xp.concatenate([xp.atleast_1d(v) for v in (c_alpha, s.drive_torque_nm, mu, in_window,
                                                   y, psi, r, vx_ref, pre * vx_weight_here)])
    return x0, p


class CasadiOps:
    """The numpy names online_data, ecu.dugoff and dbc.reference use, on CasADi symbols
    (elementwise, like numpy; both branches of `where` are evaluated, so neither may be NaN)."""

    def __init__(self):
        import casadi as ca  # build time only
        self.ca = ca

    def asarray(self, v, dtype=None):
        return v if isinstance(v, (self.ca.SX, self.ca.MX)) else self.ca.DM(np.asarray(v, float))

    def atleast_1d(self, v):
        return v if isinstance(v, (self.ca.SX, self.ca.MX)) else self.ca.DM(v)

    def array(self, items):
        return self.ca.vertcat(*items)

    def concatenate(self, items):
        return self.ca.vertcat(*items)

    def maximum(self, a, b):
        return self.ca.fmax(a, b)

    def minimum(self, a, b):
        return self.ca.fmin(a, b)

    def clip(self, a, lo, hi):
        return self.ca.fmin(self.ca.fmax(a, lo), hi)

    def where(self, cond, a, b):
        return self.ca.if_else(cond, a, b)

    def __getattr__(self, name):          # abs, sqrt, tan, exp, sin, cos, arctan, arctan2
        ca = self.ca
        return {"abs": ca.fabs, "arctan": ca.atan, "arctan2": ca.atan2}.get(name) or getattr(ca, name)


def casadi_function(controller: str, veh: Vehicle, vx_weight: float, fname: str = "online", x0_only: bool = False):
    """The CasADi Function fname(m) -> (x0, p) that ecu.codegen generates into C; x0_only: fname(m)
    -> x0, only the operations x_0 needs (the feedback on the preparation's own snapshot, whose p
    the prepared QP already holds: no Dugoff step, no references over the horizon)."""
    import casadi as ca  # build time only
    m = ca.SX.sym("m", N_MEAS)
    x0, p = online_data(controller, veh, vx_weight, m, xp=CasadiOps())
    lay = L.layout(controller)
    assert x0.shape == (lay.nx, 1) and p.shape == (lay.np, 1), (x0.shape, p.shape)
    if x0_only:
        return ca.Function(fname, [m], [x0], ["m"], ["x0"])
    return ca.Function(fname, [m], [x0, p], ["m"], ["x0", "p"])
