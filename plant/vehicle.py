"""Double-track vehicle model of the plant, stepped at a fixed rate.

Degrees of freedom: planar body (x, y, yaw; vx, vy, yaw rate), spin of the four wheels,
relaxed tyre slips (kappa, tan alpha) per wheel, steering actuator (angle, rate), brake
pressure per wheel (dead time + lag + rate limit), PI speed controller integrator, and the
lagged load-transfer accelerations. Wheel order fl, fr, rl, rr (dbc.limits.WHEELS).

Forces: Magic Formula tyres with combined slip and load dependence (plant.tyre) at quasi-static
wheel loads (longitudinal + lateral transfer with roll-centre heights and roll-stiffness split,
paper eq. (22)-(23)); aerodynamic drag; rolling resistance as a wheel torque; cross-wind side
force and yaw moment (docs/scenarios.md §4); front-wheel drive from a PI speed controller that
yields to braking (zero drive torque and a held integrator while any brake command is above
drive_yield_brake_cmd_nm) and is capped by the power limit P r / v; optional ABS (plant.abs,
per scenario); a static-friction standstill state (braked, stopped car held exactly at rest).

Integrator: semi-implicit (symplectic) Euler at dt = 1 ms, one force evaluation per step.
  Order per step: actuators -> wheel loads -> tyre slip states (the "positions" of the
  wheel/tyre and body/tyre oscillators, updated from the current velocities) -> forces at the
  new slip -> velocities (wheels, body) -> body pose from the new velocities.
  - The slip states follow Pacejka's first-order relaxation, sigma d(kappa')/dt = V_sx' - |V_x| kappa'.
    Its decay term is integrated implicitly, so the lag (time constant sigma/|V_x|: 5 ms for the
    longitudinal slip at 30 m/s) is stable at any speed; below low_speed_threshold_mps the decay
    uses that speed instead of |V_x| (slip becomes slip velocity / v_low), so nothing divides by
    a vanishing speed and standstill is well defined.
  - The stiffest remaining mode is wheel spin against the tyre's longitudinal compliance:
    omega_n = sqrt(r^2 K_x / (J sigma_kappa)) ~ 250 rad/s, so omega_n dt ~ 0.25, inside the
    symplectic-Euler stability bound of 2 with ample accuracy margin (explicit Euler or RK2 on
    the unrelaxed slip would need dt ~ J V / (K_x r^2) ~ 3 ms at 30 m/s but -> 0 at low speed).
  - Brake and rolling-resistance torques are Coulomb-like: applied implicitly, they can stop a
    wheel within a step but never reverse it (locked wheel: omega = 0 exactly, no chatter).
  - Steering actuator (11 Hz, omega_n dt = 0.07) and brake lag (dt/T_l <= 0.02) are far inside
    their bounds; brake dead times are whole steps (60 / 20 at 1 ms).
  A convergence test (tests/plant) compares dt = 1 ms against dt = 0.25 ms.
  Pure scalar Python (`math`, no numpy per step) to run ~20x faster than real time.

The plant's hot loop: VehicleSim.step runs 1000 times per simulated second and is one long
function on purpose (locals instead of attribute look-ups, no calls per wheel but the tyre's), so
this module is longer than the others; the outputs are plant/vehicle_outputs.py.
"""

from __future__ import annotations

import math
import random

from dbc.limits import GRAVITY_MPS2, ROAD_WHEEL_ANGLE_MAX_RAD, ROAD_WHEEL_RATE_MAX_RADPS
from plant.abs import Abs
from plant.params import VehicleParams
from plant.scenario import Scenario
from plant.tyre import make_magic_formula
from plant.vehicle_outputs import TRUTH_COLUMNS, VehicleOutputs


class VehicleSim(VehicleOutputs):
    """The plant's vehicle: fixed-step simulation of a scenario. See the module docstring; what it
    publishes and records (measurement, truth rows) is plant.vehicle_outputs."""

    def __init__(self, params: VehicleParams, scenario: Scenario, dt_s: float = 0.001,
                 seed: int | None = None, noise: bool = False, abs_enabled: bool | None = None):
        if not 0.0 < dt_s <= 0.002 + 1e-12:
            raise ValueError(f"dt_s = {dt_s} s: the plant integrates at >= 500 Hz (0 < dt_s <= 0.002)")
        self.params = params
        self.scenario = scenario
        self.dt_s = float(dt_s)
        self.noise = bool(noise)
        self._rng = random.Random(seed)
        self.truth_columns = TRUTH_COLUMNS
        self._tyre = make_magic_formula(params)
        use_abs = scenario.abs_enabled if abs_enabled is None else bool(abs_enabled)
        self.abs = Abs(params, self.dt_s) if use_abs else None
        p = params
        dt = self.dt_s
        g = GRAVITY_MPS2
        L = p.wheelbase_m
        m = p.mass_kg
        # --- load transfer coefficients (paper eq. (22)-(23), docs/models.md §1)
        kf, kr = p.roll_stiffness_front_nmprad, p.roll_stiffness_rear_nmprad
        h_roll = p.cg_height_m - (p.lr_m * p.roll_centre_height_front_m + p.lf_m * p.roll_centre_height_rear_m) / L
        denom = kf + kr - m * g * h_roll
        if denom <= 0.0:
            raise ValueError("roll stiffness too low for the CG height: the body would roll over statically")
        self._c_fzx = m * p.cg_height_m / (2.0 * L)
        self._c_fzyf = m / p.track_front_m * (p.lr_m * p.roll_centre_height_front_m / L + kf * h_roll / denom)
        self._c_fzyr = m / p.track_rear_m * (p.lf_m * p.roll_centre_height_rear_m / L + kr * h_roll / denom)
        self._fz_static = (p.static_wheel_load_front_n, p.static_wheel_load_front_n,
                           p.static_wheel_load_rear_n, p.static_wheel_load_rear_n)
        self._a_lt = 1.0 - math.exp(-dt / p.load_transfer_lag_s)
        # --- wheel positions (body frame)
        self._wx = (p.lf_m, p.lf_m, -p.lr_m, -p.lr_m)
        self._wy = (0.5 * p.track_front_m, -0.5 * p.track_front_m, 0.5 * p.track_rear_m, -0.5 * p.track_rear_m)
        # --- friction and stiffness scaling
        mu = scenario.mu
        self._lam_mux = mu / p.mu_ref_x
        self._lam_muy = mu / p.mu_ref_y
        self._lam_ky = (p.lambda_ky_front, p.lambda_ky_front, p.lambda_ky_rear, p.lambda_ky_rear)
        # --- brakes
        self._brk_gain = (p.torque_gain_front_nmpbar,) * 2 + (p.torque_gain_rear_nmpbar,) * 2
        self._brk_alpha = (1.0 - math.exp(-dt / p.lag_front_s),) * 2 + (1.0 - math.exp(-dt / p.lag_rear_s),) * 2
        self._brk_dpmax = (p.pressure_rate_max_front_barps * dt,) * 2 + (p.pressure_rate_max_rear_barps * dt,) * 2
        nd_f = int(round(p.dead_time_front_s / dt))
        nd_r = int(round(p.dead_time_rear_s / dt))
        self._brk_delay_steps = (nd_f, nd_f, nd_r, nd_r)
        self._brk_buf = [[0.0] * max(n, 1) for n in self._brk_delay_steps]
        self._brk_idx = [0, 0, 0, 0]
        # --- steering actuator
        wn = 2.0 * math.pi * p.natural_frequency_hz
        self._st_wn2 = wn * wn
        self._st_2zwn = 2.0 * p.damping_ratio * wn
        # --- aero / wind
        self._c_drag = 0.5 * p.air_density_kgpm3 * p.drag_coefficient * p.frontal_area_m2
        self._c_wind = 0.5 * p.air_density_kgpm3 * p.frontal_area_m2 * p.side_force_slope_per_rad
        # --- speed controller
        self._v0 = scenario.speed_set_mps
        self._pb_decel = scenario.prebrake_decel_mps2
        self._pb_duration = scenario.prebrake_duration_s
        self._pb_start_x = scenario.prebrake_start_x_m
        self._pb_t0 = None if self._pb_decel > 0.0 else -1.0  # None: armed; -1: no pre-braking
        self.reset()

    # ----------------------------------------------------------------------------------------
    def _resist_torque_ff(self, v: float) -> float:
        p = self.params
        return p.wheel_radius_m * (self._c_drag * v * v + p.rolling_resistance_coeff * p.mass_kg * GRAVITY_MPS2)

    def reset(self) -> None:
        """Initial state: straight ahead at the set speed, in equilibrium with the speed controller."""
        p = self.params
        v0 = self._v0
        self.time_s = 0.0
        self.step_count = 0
        self.frame_seq = 0                  # local road frame (re-based on a track, plant.track)
        self.x_m = 0.0
        self.y_m = 0.0
        self.yaw_rad = 0.0
        self.vx_mps = v0
        self.vy_mps = 0.0
        self.yaw_rate_radps = 0.0
        self.ax_mps2 = 0.0
        self.ay_mps2 = 0.0
        self._axf = 0.0
        self._ayf = 0.0
        self.road_wheel_angle_rad = 0.0
        self.road_wheel_rate_radps = 0.0
        self.speed_set_mps = v0
        self._speed_int = 0.0  # PI integrator; the resistance feed-forward is separate
        self.drive_torque_nm = self._resist_torque_ff(v0)
        omega0 = v0 / p.wheel_radius_m
        self.wheel_speed_radps = [omega0] * 4
        self._wheel_vcx = [v0] * 4          # wheel-centre speed along the wheel (ABS slip), last step
        self.held = False                   # static friction at standstill (see step)
        if self.abs is not None:
            self.abs.reset()
        self.kappa = [0.0] * 4
        self.tan_alpha = [0.0] * 4
        self.brake_pressure_bar = [0.0] * 4
        self.brake_torque_nm = [0.0] * 4
        self.fx_n = [0.0] * 4
        self.fy_n = [0.0] * 4
        self.fz_n = list(self._fz_static)
        self.steer_cmd_rad = 0.0
        self.brake_cmd_nm = [0.0] * 4
        self.drag_force_n = self._c_drag * v0 * v0
        self.wind_fy_n = 0.0
        self.wind_mz_nm = 0.0
        for buf in self._brk_buf:
            buf[:] = [0.0] * len(buf)
        self._brk_idx = [0, 0, 0, 0]
        self._pb_t0 = None if self._pb_decel > 0.0 else -1.0
        # a sensor bias is a property of the run: fixed per seed
        if self.noise:
            rng = self._rng
            self._bias = (p.bias_yaw_rate_radps * rng.uniform(-1, 1), p.bias_ax_mps2 * rng.uniform(-1, 1),
                          p.bias_ay_mps2 * rng.uniform(-1, 1))
        else:
            self._bias = (0.0, 0.0, 0.0)

    def rebase(self, dx_m: float, dy_m: float, scenario: Scenario, frame_modulo: int = 16) -> None:
        """Move to the next local road frame of a track (plant.track): the pose shifts by (dx, dy)
        (a translation: velocities and heading stay), the road's friction and the set speed
        become the next manoeuvre's."""
        p = self.params
        self.x_m -= dx_m
        self.y_m -= dy_m
        self.frame_seq = (self.frame_seq + 1) % frame_modulo
        self._lam_mux = scenario.mu / p.mu_ref_x
        self._lam_muy = scenario.mu / p.mu_ref_y
        self._v0 = self.speed_set_mps = scenario.speed_set_mps

    # ----------------------------------------------------------------------------------------
    def set_command(self, road_wheel_angle_cmd_rad: float, brake_torque_cmd_nm) -> None:
        """Actuator commands, held until changed: road-wheel angle [rad] and brake torque per wheel [N m]."""
        a = float(road_wheel_angle_cmd_rad)
        if not math.isfinite(a):
            raise ValueError(f"steering command {road_wheel_angle_cmd_rad!r} is not finite")
        if len(brake_torque_cmd_nm) != 4:
            raise ValueError("brake_torque_cmd_nm needs 4 values (fl, fr, rl, rr)")
        cmds = []
        for t in brake_torque_cmd_nm:
            t = float(t)
            if not math.isfinite(t):
                raise ValueError(f"brake torque command {t!r} is not finite")
            cmds.append(t if t > 0.0 else 0.0)
        self.steer_cmd_rad = max(-ROAD_WHEEL_ANGLE_MAX_RAD, min(ROAD_WHEEL_ANGLE_MAX_RAD, a))
        self.brake_cmd_nm = cmds

    def advance(self, duration_s: float) -> int:
        """Step for round(duration_s / dt_s) steps; returns the number of steps taken."""
        n = int(round(duration_s / self.dt_s))
        step = self.step
        for _ in range(n):
            step()
        return n

    # ----------------------------------------------------------------------------------------
    def step(self) -> None:
        """One fixed integration step of dt_s (semi-implicit Euler, see the module docstring)."""
        p = self.params
        dt = self.dt_s
        t = self.time_s
        vx = self.vx_mps
        vy = self.vy_mps
        r = self.yaw_rate_radps
        psi = self.yaw_rad

        # --- steering actuator: 2nd order with rate and angle limits
        d = self.road_wheel_angle_rad
        dd = self.road_wheel_rate_radps
        dd += dt * (self._st_wn2 * (self.steer_cmd_rad - d) - self._st_2zwn * dd)
        if dd > ROAD_WHEEL_RATE_MAX_RADPS:
            dd = ROAD_WHEEL_RATE_MAX_RADPS
        elif dd < -ROAD_WHEEL_RATE_MAX_RADPS:
            dd = -ROAD_WHEEL_RATE_MAX_RADPS
        d += dt * dd
        if d > ROAD_WHEEL_ANGLE_MAX_RAD:
            d, dd = ROAD_WHEEL_ANGLE_MAX_RAD, 0.0
        elif d < -ROAD_WHEEL_ANGLE_MAX_RAD:
            d, dd = -ROAD_WHEEL_ANGLE_MAX_RAD, 0.0
        self.road_wheel_angle_rad = d
        self.road_wheel_rate_radps = dd
        cd = math.cos(d)
        sd = math.sin(d)

        # --- brakes: torque cmd -> calibrated pressure -> dead time -> lag -> rate limit
        pmax = p.pressure_max_bar
        gains = self._brk_gain
        press = self.brake_pressure_bar
        tb = self.brake_torque_nm
        cmd = self.brake_cmd_nm
        bufs = self._brk_buf
        idxs = self._brk_idx
        alphas = self._brk_alpha
        dpmaxs = self._brk_dpmax
        ndel = self._brk_delay_steps
        abs_ctl = self.abs
        if abs_ctl is not None:
            abs_ctl.update(self.wheel_speed_radps, self._wheel_vcx)
        for i in range(4):
            g_i = gains[i]
            pc = cmd[i] / g_i
            if pc > pmax:
                pc = pmax
            n_i = ndel[i]
            if n_i:
                buf = bufs[i]
                k = idxs[i]
                pdel = buf[k]
                buf[k] = pc
                k += 1
                idxs[i] = 0 if k == n_i else k
            else:
                pdel = pc
            pa = press[i]
            dp = (pdel - pa) * alphas[i]
            lim = dpmaxs[i]
            if dp > lim:
                dp = lim
            elif dp < -lim:
                dp = -lim
            if abs_ctl is not None:
                pa = abs_ctl.limit(i, pa, pa + dp)
            else:
                pa += dp
            press[i] = pa
            tb[i] = g_i * pa

        # --- speed controller (PI + resistance feed-forward), drive torque >= 0 only
        v0 = self._v0
        pb_t0 = self._pb_t0
        if pb_t0 is None:
            if self.x_m >= self._pb_start_x:
                self._pb_t0 = pb_t0 = t
            vset = v0
        elif pb_t0 >= 0.0:
            tau = t - pb_t0
            if tau > self._pb_duration:
                tau = self._pb_duration
            vset = v0 - self._pb_decel * tau
        else:
            vset = v0
        r_w = p.wheel_radius_m
        ff = r_w * (self._c_drag * vset * vset + p.rolling_resistance_coeff * p.mass_kg * GRAVITY_MPS2)
        e = vset - vx
        integ = self._speed_int
        u = ff + p.speed_kp_nm_per_mps * e + integ
        tmax = p.drive_torque_max_nm
        v_pow = vx if vx > 1.0 else 1.0
        t_pow = p.drive_power_max_w * r_w / v_pow
        if t_pow < tmax:
            tmax = t_pow
        yield_nm = p.drive_yield_brake_cmd_nm
        if cmd[0] > yield_nm or cmd[1] > yield_nm or cmd[2] > yield_nm or cmd[3] > yield_nm:
            u = 0.0                         # brake request wins; integrator held (anti-windup)
        elif u >= tmax:
            u = tmax
            if e < 0.0:
                integ += p.speed_ki_nm_per_m * e * dt
        elif u <= 0.0:
            u = 0.0
            if e > 0.0:
                integ += p.speed_ki_nm_per_m * e * dt
        else:
            integ += p.speed_ki_nm_per_m * e * dt
        self._speed_int = integ
        self.speed_set_mps = vset
        t_drive_w = 0.5 * u

        # --- wheel loads (quasi-static transfer on lagged accelerations)
        axf = self._axf
        ayf = self._ayf
        dfx = self._c_fzx * axf
        dfyf = self._c_fzyf * ayf
        dfyr = self._c_fzyr * ayf
        fzs = self._fz_static
        fz_l = self.fz_n
        fz_l[0] = fzs[0] - dfx - dfyf
        fz_l[1] = fzs[1] - dfx + dfyf
        fz_l[2] = fzs[2] + dfx - dfyr
        fz_l[3] = fzs[3] + dfx + dfyr

        # --- standstill: static friction holds a stopped car whose locked wheels' brakes can hold it
        if self._holds_at_rest(vx, vy, r, tb, t_drive_w):
            self._step_held(u)
            return
        self.held = False

        # --- wheels: slip relaxation, tyre forces, spin
        tyre = self._tyre
        lam_mux = self._lam_mux
        lam_muy = self._lam_muy
        lam_ky = self._lam_ky
        wxs = self._wx
        wys = self._wy
        vcxs = self._wheel_vcx
        omegas = self.wheel_speed_radps
        kap = self.kappa
        tal = self.tan_alpha
        fxl = self.fx_n
        fyl = self.fy_n
        inv_sk = 1.0 / p.relaxation_length_longitudinal_m
        inv_sa = 1.0 / p.relaxation_length_lateral_m
        vlow = p.low_speed_threshold_mps
        inv_j = dt / p.wheel_inertia_kgm2
        frr = p.rolling_resistance_coeff * r_w
        sum_fx = 0.0
        sum_fy = 0.0
        sum_mz = 0.0
        for i in range(4):
            xw = wxs[i]
            yw = wys[i]
            vxw = vx - r * yw
            vyw = vy + r * xw
            if i < 2:
                vcx = vxw * cd + vyw * sd
                vcy = vyw * cd - vxw * sd
            else:
                vcx = vxw
                vcy = vyw
            vcxs[i] = vcx
            va = vcx if vcx >= 0.0 else -vcx
            if va < vlow:
                va = vlow
            om = omegas[i]
            # implicit decay: k' = (k + dt (omega r - Vcx)/sigma) / (1 + dt |V|/sigma)
            k = (kap[i] + dt * (om * r_w - vcx) * inv_sk) / (1.0 + dt * va * inv_sk)
            ta = (tal[i] - dt * vcy * inv_sa) / (1.0 + dt * va * inv_sa)
            kap[i] = k
            tal[i] = ta
            fz = fz_l[i]
            if fz < 0.0:
                fz = 0.0
                fz_l[i] = 0.0
            fx, fy = tyre(k, ta, fz, lam_mux, lam_muy, lam_ky[i])
            fxl[i] = fx
            fyl[i] = fy
            # wheel spin; brake + rolling resistance applied as Coulomb torque (can lock, never reverse)
            tres = (tb[i] + frr * fz) * inv_j
            om_free = om + ((t_drive_w if i < 2 else 0.0) - r_w * fx) * inv_j
            if om_free > tres:
                om = om_free - tres
            elif om_free < -tres:
                om = om_free + tres
            else:
                om = 0.0
            omegas[i] = om
            if i < 2:
                fxb = fx * cd - fy * sd
                fyb = fx * sd + fy * cd
            else:
                fxb = fx
                fyb = fy
            sum_fx += fxb
            sum_fy += fyb
            sum_mz += xw * fyb - yw * fxb

        # --- aerodynamics and cross-wind (docs/scenarios.md §4), wind blowing towards road -y
        drag = self._c_drag * vx * (vx if vx >= 0.0 else -vx)
        vw = self.scenario.wind_speed_mps
        if vw > 0.0:
            vref = vx if vx > 1.0 else 1.0
            beta_w = math.atan(vw / vref)
            fw = -self._c_wind * beta_w * (vx * vx + vw * vw)       # road-frame y force
            fwx = fw * math.sin(psi)
            fwy = fw * math.cos(psi)
            mw = p.wind_force_arm_m * fwy
        else:
            fwx = fwy = mw = 0.0
        self.drag_force_n = drag
        self.wind_fy_n = fwy
        self.wind_mz_nm = mw

        # --- body
        m = p.mass_kg
        ax = (sum_fx - drag + fwx) / m
        ay = (sum_fy + fwy) / m
        vx_new = vx + dt * (ax + vy * r)
        vy_new = vy + dt * (ay - vx * r)
        r_new = r + dt * (sum_mz + mw) / p.yaw_inertia_kgm2
        psi_new = psi + dt * r_new
        cp = math.cos(psi_new)
        sp = math.sin(psi_new)
        self.x_m += dt * (vx_new * cp - vy_new * sp)
        self.y_m += dt * (vx_new * sp + vy_new * cp)
        self.yaw_rad = psi_new
        self.vx_mps = vx_new
        self.vy_mps = vy_new
        self.yaw_rate_radps = r_new
        self.ax_mps2 = ax
        self.ay_mps2 = ay
        a_lt = self._a_lt
        self._axf = axf + (ax - axf) * a_lt
        self._ayf = ayf + (ay - ayf) * a_lt
        self.drive_torque_nm = u
        self.step_count += 1
        self.time_s = self.step_count * dt

    # ----------------------------------------------------------------------------------------
    def _holds_at_rest(self, vx: float, vy: float, r: float, tb, t_drive_w: float) -> bool:
        """Static friction: entered below standstill_speed_mps with all four wheels locked, kept
        while the brake torques (as a force at the tyres) exceed the drive and wind forces."""
        p = self.params
        if not self.held:
            v_st = p.standstill_speed_mps
            if vx * vx + vy * vy >= v_st * v_st or abs(r) * p.wheelbase_m >= v_st:
                return False
            om = self.wheel_speed_radps
            if om[0] != 0.0 or om[1] != 0.0 or om[2] != 0.0 or om[3] != 0.0:
                return False
        f_hold = (tb[0] + tb[1] + tb[2] + tb[3]) / p.wheel_radius_m
        f_push = 2.0 * abs(t_drive_w) / p.wheel_radius_m + abs(self.wind_fy_n)
        return f_hold > f_push

    def _step_held(self, drive_torque_nm: float) -> None:
        """One step at rest: no motion, no slip (the tyres' static reaction is not a slip force)."""
        self.held = True
        self.vx_mps = self.vy_mps = self.yaw_rate_radps = 0.0
        self.ax_mps2 = self.ay_mps2 = 0.0
        for lst in (self.wheel_speed_radps, self.kappa, self.tan_alpha, self.fx_n, self.fy_n, self._wheel_vcx):
            lst[:] = [0.0] * 4
        a_lt = self._a_lt
        self._axf -= self._axf * a_lt
        self._ayf -= self._ayf * a_lt
        self.drag_force_n = 0.0
        self.drive_torque_nm = drive_torque_nm
        self.step_count += 1
        self.time_s = self.step_count * self.dt_s


__all__ = ["VehicleSim", "TRUTH_COLUMNS"]
