"""What every KPI of `hil analyze` means: printed under 'definitions' by `hil analyze --json`,
and explained at length in docs/ (KPI conventions)."""

DEFINITIONS = {
    "time_base": "control KPIs on plant simulation time (plant_step * plant_dt); bus timing on frame timestamps",
    "window": "control KPIs from the lane-change trigger (first sample with CG x >= trigger_x) to the end of the trace",
    "overshoot_pct": "M_p = max(0, max(y) - y_final) / |y_final - y_trigger| * 100, y_final = last y (MATLAB stepinfo)",
    "overshoot_vs_ref_pct": "as overshoot_pct but with the reference's final value as y_final",
    "rise_s": "T_r: first reach of 90 % minus first reach of 10 % of the step y_trigger -> y_final",
    "settling_s": "T_s: from the trigger until |y - y_final| stays within 2 % of the step for good",
    "y_rms_m/psi_rms_rad/r_rms_radps": "sqrt(mean(e^2)) of y - y_ref, wrap(yaw - psi_ref), r - r_ref; reference "
                                       "rebuilt with dbc.reference.lane_change_reference at the measured x and vx",
    "*_nrmse_pct": "RMS / max|reference| * 100 over the same window",
    "dtc_m": "lateral distance lead left-rear corner -> SV right-front corner when that corner reaches the lead's "
             "rear x; 0 on any footprint overlap (SV: width 1.8 m, CG-front 1.95 m, CG-rear 2.65 m, yaw-oriented)",
    "d_off_m": "y_ref - y at the last sample",
    "brake_after_settling_nm": "peak |brake torque| of any wheel, actual, from the settling instant (trigger sample "
                               "+ settling_s) to the end of the trace; from the truth CSV (every plant step) when "
                               "given, else VEH_BRAKE (control.brake_after_settling.actual_source); None if it never settles",
    "brake_cmd_after_settling_nm": "the same for the commanded torque (ECU_BRAKE_CMD at its bus time mapped to "
                                   "simulation time)",
    "brake_differential_end_nm": "|(fl + rl) - (fr + rr)| actual brake torque at the last sample: differential "
                                 "braking still held at the end of the run (a yaw trim)",
    "wheel_lock_events": "per wheel (fl, fr, rl, rr): runs of slip 1 - omega r / vx > 0.5 lasting >= 50 ms at vx > 2 m/s "
                         "(tools.kpi.wheel_lock; omega from VEH_WHEEL, r 0.31 m); control.wheel_lock has the times",
    "ay_max_mps2": "max |a_y| of VEH_STEER_ACC over the whole trace",
    "beta": "beta = atan(vy / vx); beta rate by central differences on simulation time",
    "period_ms_*": "accepted ECU_STEER_CMD to accepted ECU_STEER_CMD (frames that passed the receive checks; "
                   "duplicate copies and rejected frames left out) on frame timestamps after the warm-up; "
                   "p99_dev = p99 |period - 35 ms|",
    "integrity": "ok | suspect | failed (tools/analysis/integrity.py): conflicts (same id and counter, other bytes), "
                 "counter divergence (a second consistent stream) and implausible state jumps (dbc.integrity); "
                 "not ok: kpis_trusted false, the KPIs cannot be trusted",
    "latency_ms_*": "command (ECU_STEER_CMD completing a command pair) minus the latest complete state sample before it",
    "deadline_misses/fallback_cycles": "sum of the increments of the ECU_COUNTERS counters over the trace, taken "
                                       "modulo 2^length (the counters roll over, DBC CounterMode): a wrap counts +1",
    "track": "a trace with more than one local road frame (VEH_TIME.frame_seq): per manoeuvre (the samples of one frame, "
             "against that frame's announcement) DTC and overshoot as above, a right lane change mirrored; their "
             "distributions; dtc_m is then the smallest, overshoot_pct the largest, collision any",
    "health": "per minute of simulation time: deadline misses and fallback cycles (counter increments), command-period "
              "p99 |dev|, state-to-command latency p99, solve time p99; rss_mb, cpu_s, queue depths from the ECU's "
              "summary (--ecu-summary); health_worst: the largest over the minutes, the last partial one included",
    "tail_cycles/tail_fault_cycles": "ECU cycles (and FAULT cycles among them) more than one cycle after the plant's last "
                                     "state sample: counted apart, left out of every timing statistic and count",
    "jitter_ms_p99": "per message, p99 |period - DBC cycle time| of the accepted frames (count; wire_count: all on the wire)",
    "bus_load_pct": "frames x worst-case stuffed bits (tools.dbc_report.frame_bits_worst_case) / duration / 500 kbit/s",
}
