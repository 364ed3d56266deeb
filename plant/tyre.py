"""Magic Formula tyre (Pacejka MF 5.2, planar subset) with combined slip and load dependence.

Coefficients: Pacejka, "Tire and Vehicle Dynamics", 2nd ed. (2006), Table A3.1, 205/60R15
91V (see plant/params/sedan.toml for the transcription and what is left out and why).

Sign convention here (not ISO): kappa > 0 driving, kappa < 0 braking; the slip quantity on
the lateral side is tan(alpha) with alpha > 0 producing Fy > 0 (to the tyre's left). In
steady state kappa = -V_sx / |V_cx| and tan(alpha) = -V_sy / |V_cx| (V_s: slip velocity of the
contact point). The ISO-signed PDY1/PKY1 are used by magnitude.

The force function is a closure over the coefficients (fast local access), pure scalar
`math`: it is called four times per plant step.
"""

from __future__ import annotations

import math

from plant.params import VehicleParams


def make_magic_formula(p: VehicleParams):
    """Return forces(kappa, tan_alpha, fz_n, lam_mux, lam_muy, lam_ky) -> (fx_n, fy_n).

    lam_mux / lam_muy scale the peak friction (road mu / mu_ref), lam_ky the cornering stiffness.
    Pure slip, MF 5.2 (zero camber, no shifts):
      Fx0 = Dx sin(Cx atan(Bx k - Ex (Bx k - atan(Bx k)))), Dx = mux Fz, Bx = Kx / (Cx Dx)
      Fy0 likewise with Ky = |PKY1| Fz0 sin(PKY4 atan(Fz / (PKY2 Fz0))).
    Combined slip (cosine weighting): Fx = Gxa Fx0, Gxa = cos(RCX1 atan(Bxa tan a)),
      Bxa = RBX1 cos(atan(RBX2 k)); Fy = Gyk Fy0, Gyk = cos(RCY1 atan(Byk k)), Byk = RBY1 cos(atan(RBY2 tan a)).
    cos(atan(x)) is written 1/sqrt(1+x^2) and sin(2 atan z) as 2z/(1+z^2) (exact, and cheaper).
    G is clipped at >= 0: with RC > 1 the cosine would turn negative at extreme slip.
    """
    fz0 = p.fz_nominal_n
    inv_fz0 = 1.0 / fz0
    pcx1, pdx1, pdx2 = p.pcx1, p.pdx1, p.pdx2
    pex1, pex2, pex3 = p.pex1, p.pex2, p.pex3
    pkx1, pkx2, pkx3 = p.pkx1, p.pkx2, p.pkx3
    pcy1 = p.pcy1
    pdy1, pdy2 = -p.pdy1, -p.pdy2          # ISO signs -> magnitude convention
    pey1, pey2 = p.pey1, p.pey2
    kyz = abs(p.pky1) * fz0
    inv_pky2fz0 = 1.0 / (p.pky2 * fz0)
    pky4 = p.pky4
    ky_exact_sin2 = pky4 == 2.0
    rbx1, rbx2, rcx1 = p.rbx1, p.rbx2, p.rcx1
    rby1, rby2, rcy1 = p.rby1, p.rby2, p.rcy1
    atan = math.atan
    sin = math.sin
    cos = math.cos
    exp = math.exp
    sqrt = math.sqrt

    def forces(kappa: float, ta: float, fz: float, lam_mux: float, lam_muy: float, lam_ky: float):
        if fz <= 0.0:
            return 0.0, 0.0
        dfz = (fz - fz0) * inv_fz0
        # --- pure longitudinal
        dx = (pdx1 + pdx2 * dfz) * lam_mux * fz
        kx = fz * (pkx1 + pkx2 * dfz) * exp(pkx3 * dfz)
        bx = kx / (pcx1 * dx + 1e-9)
        ex = pex1 + (pex2 + pex3 * dfz) * dfz
        if ex > 1.0:
            ex = 1.0
        bk = bx * kappa
        fx0 = dx * sin(pcx1 * atan(bk - ex * (bk - atan(bk))))
        # --- pure lateral
        dy = (pdy1 + pdy2 * dfz) * lam_muy * fz
        z = fz * inv_pky2fz0
        if ky_exact_sin2:
            ky = kyz * 2.0 * z / (1.0 + z * z) * lam_ky
        else:
            ky = kyz * sin(pky4 * atan(z)) * lam_ky
        by = ky / (pcy1 * dy + 1e-9)
        ey = pey1 + pey2 * dfz
        if ey > 1.0:
            ey = 1.0
        ba = by * ta
        fy0 = dy * sin(pcy1 * atan(ba - ey * (ba - atan(ba))))
        # --- combined slip weighting
        t = rbx2 * kappa
        gxa = cos(rcx1 * atan(rbx1 / sqrt(1.0 + t * t) * ta))
        t = rby2 * ta
        gyk = cos(rcy1 * atan(rby1 / sqrt(1.0 + t * t) * kappa))
        if gxa < 0.0:
            gxa = 0.0
        if gyk < 0.0:
            gyk = 0.0
        return gxa * fx0, gyk * fy0

    return forces
