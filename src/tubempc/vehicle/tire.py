"""Pacejka Magic Formula tire with load sensitivity, friction scaling and combined slip.

Per wheel. Friction scales the peak force only: B = K / (C D) keeps the small-slip slope
B C D equal to the cornering (or slip) stiffness K(Fz) at every mu (the similarity method).
Signs: lateral force F_y = -MF(alpha) (restoring), so dF_y/dalpha = -K_y < 0 as in Table I.
"""

from __future__ import annotations

import math

from numba import njit

FZ_MIN = 1.0  # [N] below this load a wheel is airborne and carries no force


@njit(cache=True)
def magic_formula(slip: float, B: float, C: float, D: float, E: float) -> float:
    """D sin(C atan(B s - E (B s - atan(B s)))) (Pacejka 2012, Eq. 4.49)."""
    Bs = B * slip
    return D * math.sin(C * math.atan(Bs - E * (Bs - math.atan(Bs))))


@njit(cache=True)
def cornering_stiffness(Fz: float, Fz0: float, K_nom: float, p_Ky2: float) -> float:
    """Degressive cornering stiffness K_y(Fz) > 0 [N/rad], K_y(Fz0) = K_nom (Pacejka p_Ky1/2)."""
    return K_nom * math.sin(2.0 * math.atan(Fz / (p_Ky2 * Fz0))) / math.sin(
        2.0 * math.atan(1.0 / p_Ky2))


@njit(cache=True)
def tire_forces(alpha: float, kappa: float, Fz: float, Fz0: float, K_nom: float, mu: float,
                C_y: float, E_y: float, p_Ky2: float, p_Dy2: float,
                C_x: float, E_x: float, Kx_per_Fz: float, p_Dx2: float,
                B_x_alpha: float, B_y_kappa: float) -> tuple[float, float]:
    """Longitudinal and lateral force [N] in the wheel frame.

    alpha: slip angle [rad] (atan of wheel-frame lateral over longitudinal velocity);
    kappa: slip ratio [-]; Fz: vertical load [N]; Fz0: nominal load [N]; K_nom: cornering
    stiffness at Fz0 [N/rad]; mu: road friction [-].
    """
    if Fz < FZ_MIN:
        return 0.0, 0.0
    dfz = Fz / Fz0 - 1.0
    D_y = mu * (1.0 + p_Dy2 * dfz) * Fz
    K_y = cornering_stiffness(Fz, Fz0, K_nom, p_Ky2)
    F_y0 = -magic_formula(alpha, K_y / (C_y * D_y), C_y, D_y, E_y)
    D_x = mu * (1.0 + p_Dx2 * dfz) * Fz
    F_x0 = magic_formula(kappa, Kx_per_Fz * Fz / (C_x * D_x), C_x, D_x, E_x)
    # Combined slip: cosine weighting functions (Pacejka 2012, Sec. 4.3.2, simplified).
    G_x = math.cos(math.atan(B_x_alpha * alpha))
    G_y = math.cos(math.atan(B_y_kappa * kappa))
    return F_x0 * G_x, F_y0 * G_y
