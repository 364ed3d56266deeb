"""Sizes, orderings and bounds of the three OCPs, shared by generator and runtime.

No CasADi here (the runtime imports it). The generator (ecu.ocp) builds its symbols
in exactly this order, and the runtime fills the C solver's buffers from it.

Decision vector, stage-wise (docs/models.md §4.1): w = [x_0, u_0, x_1, u_1, ...,
x_{N-1}, u_{N-1}, x_N], where u_k = [controls, slacks]. The slacks of stage k relax the
soft path constraints on x_k (k = 1..N-1); x_0 is pinned (lbx = ubx) and x_N carries no
path constraint (it has no slack and the terminal cost already pulls it back).

Constraint vector: g = [gap_0, gap_1, path_1, gap_2, path_2, ..., gap_{N-1}, path_{N-1}],
gap_k = x_{k+1} - F(x_k, u_k) = 0, path_k <= 0 (all path rows are soft).

Parameter vector p (online data, constant for one solve):
  [c_alpha_non fl fr rl rr (N/rad, Dugoff-scaled, constant over the horizon),
   drive_torque_front (N m, total, split equally), mu, ibd_on (0/1),
   y_ref[1..N], psi_ref[1..N], r_ref[1..N], vx_ref[1..N], vx_weight[1..N]]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbc import limits

CONTROLLERS = ("planar", "nl-bicycle", "lin-bicycle")
N = limits.HORIZON_STEPS
TS = limits.ECU_CYCLE_S

# No longitudinal position x: no cost, constraint or dynamics of the OCP reads it (the
# references over the horizon are online data, computed from the measured x in ecu.online),
# so it was a dead state that only widened HPIPM's Riccati blocks (docs/models.md §3).
PLANAR_STATES = ("vx", "vy", "r", "psi", "y", "delta",
                 "tb_act_fl", "tb_act_fr", "tb_act_rl", "tb_act_rr",
                 "tb_cal_fl", "tb_cal_fr", "tb_cal_rl", "tb_cal_rr")
BICYCLE_STATES = PLANAR_STATES[:6]
# state indices, by name (the bicycles' states are the planar model's first six)
VX, VY, R, PSI, Y, DELTA = (PLANAR_STATES.index(n) for n in ("vx", "vy", "r", "psi", "y", "delta"))
TB_ACT = slice(PLANAR_STATES.index("tb_act_fl"), PLANAR_STATES.index("tb_act_rr") + 1)   # kN m, fl fr rl rr
TB_CAL = slice(PLANAR_STATES.index("tb_cal_fl"), PLANAR_STATES.index("tb_cal_rr") + 1)   # kN m, fl fr rl rr
TB = slice(TB_ACT.start, TB_CAL.stop)                                                     # both groups
PLANAR_CONTROLS = ("d_delta", "d_tb_fl", "d_tb_fr", "d_tb_rl", "d_tb_rr")
BICYCLE_CONTROLS = ("d_delta",)
# One slack per stage relaxes all soft rows of that stage (an L-infinity relaxation in
# units of "fraction of the limit"). One slack, not one per group, because every extra
# control widens HPIPM's Riccati blocks and costs ~10 % of the solve time each.
PLANAR_SLACKS = ("s_soft",)
BICYCLE_SLACKS = ("s_soft",)
# soft path rows per stage, and which slack relaxes each
# No g-g row (12) for planar: with one mu for all wheels the four Kamm circles (17)
# imply it (see ecu/ocp.py); the bicycles have no Kamm circles and keep it.
PLANAR_PATH = (("beta", 0), ("beta_rate", 0),
               ("kamm_fl", 0), ("kamm_fr", 0), ("kamm_rl", 0), ("kamm_rr", 0), ("ibd", 0))
BICYCLE_PATH = (("beta", 0), ("beta_rate", 0), ("gg", 0))
# Brake torques inside the OCP are in kN m (rates kN m/s): keeps the IPM's primal and
# dual scales within a few decades of the other states (N m made HPIPM take 2x the
# iterations). The controller converts at its boundary.
TORQUE_SCALE_NM = 1000.0

# parameter offsets
P_CALPHA = 0
P_DRIVE = 4
P_MU = 5
P_IBD = 6
P_YREF = 7
P_PSIREF = P_YREF + N
P_RREF = P_PSIREF + N
P_VXREF = P_RREF + N
P_VXW = P_VXREF + N
NP = P_VXW + N

INF = np.inf


@dataclass(frozen=True)
class Layout:
    name: str
    states: tuple
    controls: tuple
    slacks: tuple
    path: tuple
    N: int = N

    @property
    def nx(self) -> int:
        return len(self.states)

    @property
    def nc(self) -> int:
        """Physical controls (the first entries of u)."""
        return len(self.controls)

    @property
    def nu(self) -> int:
        return len(self.controls) + len(self.slacks)

    @property
    def npath(self) -> int:
        return len(self.path)

    @property
    def nw(self) -> int:
        return self.N * (self.nx + self.nu) + self.nx

    @property
    def ng(self) -> int:
        return self.N * self.nx + (self.N - 1) * self.npath

    @property
    def np(self) -> int:
        return NP

    @property
    def has_brakes(self) -> bool:
        return "tb_cal_fl" in self.states

    def x_index(self, k: int) -> int:
        return k * (self.nx + self.nu)

    def u_index(self, k: int) -> int:
        return k * (self.nx + self.nu) + self.nx

    def split(self, w: np.ndarray):
        """(X (N+1, nx), U (N, nu)) views of a decision vector."""
        stride = self.nx + self.nu
        body = w[: self.N * stride].reshape(self.N, stride)
        X = np.vstack([body[:, : self.nx], w[self.N * stride:][None, :]])
        return X, body[:, self.nx:]

    def join(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        stride = self.nx + self.nu
        w = np.empty(self.nw)
        body = w[: self.N * stride].reshape(self.N, stride)
        body[:, : self.nx] = X[: self.N]
        body[:, self.nx:] = U
        w[self.N * stride:] = X[self.N]
        return w

    def state_bounds(self):
        lb = np.full(self.nx, -INF)
        ub = np.full(self.nx, INF)
        lb[VX], ub[VX] = limits.SPEED_MIN_MPS, limits.SPEED_MAX_MPS          # (7)
        lb[DELTA], ub[DELTA] = -limits.ROAD_WHEEL_ANGLE_MAX_RAD, limits.ROAD_WHEEL_ANGLE_MAX_RAD  # (10)
        if self.has_brakes:                                                  # (13)-(14)
            # on the commanded torque only: the actual torque follows it through a
            # first-order lag, a convex combination of values in [0, max], so a box on
            # it is redundant (and would only add active bounds to the IPM)
            lb[TB_CAL], ub[TB_CAL] = 0.0, np.array(limits.BRAKE_TORQUE_MAX_NM) / TORQUE_SCALE_NM
        return lb, ub

    def control_bounds(self):
        lb = np.zeros(self.nu)
        ub = np.full(self.nu, INF)                      # slacks in [0, inf)
        lb[0], ub[0] = -limits.ROAD_WHEEL_RATE_MAX_RADPS, limits.ROAD_WHEEL_RATE_MAX_RADPS  # (11)
        if self.has_brakes:
            # (15)-(16) on the commanded torque rate: the first-order lag then keeps the
            # actual torque rate within the same bound (its step response is monotone).
            for j, rmax in enumerate(limits.BRAKE_TORQUE_RATE_MAX_NMPS):
                lb[1 + j], ub[1 + j] = -rmax / TORQUE_SCALE_NM, rmax / TORQUE_SCALE_NM
        return lb, ub

    def w_bounds(self):
        """(lbw, ubw) with the x_0 block left open (the runtime pins it each solve)."""
        xl, xu = self.state_bounds()
        ul, uu = self.control_bounds()
        u0l, u0u = ul.copy(), uu.copy()
        u0l[self.nc:] = 0.0
        u0u[self.nc:] = 0.0                              # no path rows on x_0: its slacks are unused
        X_l = np.tile(xl, (self.N + 1, 1))
        X_u = np.tile(xu, (self.N + 1, 1))
        U_l = np.tile(ul, (self.N, 1))
        U_u = np.tile(uu, (self.N, 1))
        U_l[0], U_u[0] = u0l, u0u
        return self.join(X_l, U_l), self.join(X_u, U_u)

    def g_bounds(self):
        lbg = np.zeros(self.ng)
        ubg = np.zeros(self.ng)
        k = 0
        for i in range(self.N):
            k += self.nx
            if i > 0:
                lbg[k:k + self.npath] = -INF
                k += self.npath
        return lbg, ubg


LAYOUTS = {
    "planar": Layout("planar", PLANAR_STATES, PLANAR_CONTROLS, PLANAR_SLACKS, PLANAR_PATH),
    "nl-bicycle": Layout("nl-bicycle", BICYCLE_STATES, BICYCLE_CONTROLS, BICYCLE_SLACKS, BICYCLE_PATH),
    "lin-bicycle": Layout("lin-bicycle", BICYCLE_STATES, BICYCLE_CONTROLS, BICYCLE_SLACKS, BICYCLE_PATH),
}


def layout(name: str) -> Layout:
    try:
        return LAYOUTS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}, expected one of {CONTROLLERS}") from None
