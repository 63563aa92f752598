"""Model-based ocean-current observer (paper §2.3, eq. 15-17; Borhaug et al.).

    M nu_hat_dot   = -C_RB(nu) nu - g(eta) + tau_H_hat + tau_c + K_1 (nu - nu_hat)       (15)
    nu_c_hat_dot   = -S_c(omega) nu_c_hat + K_2 (nu - nu_hat)                           (16)
    tau_H_hat      = -C_A(nu_r) nu_r - D(nu_r) nu_r + A_c(nu_c_hat) nu_r,  nu_r = nu_hat - nu_c_hat   (17)

with A_c(nu_c_hat) nu_r = -M_A S_c(omega) nu_c_hat, the corrected sign of liva_fsw.core.model
(the paper's +M_A S_c only with ``[model] paper_ac_sign = true``; ``vp``'s last element).

with K_2 = 2 I and K_1 = (I + M_A + M_RB) K_2 (§4).  The current is irrotational (eq. 9), so the
angular part of nu_c_hat is held at zero.  Integrated with explicit Euler at the control rate.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from liva_fsw.core.kinematics import cross_t, mv6_t
from liva_fsw.core.model import _arr6, _sub6, coriolis_times_t, gvect_t, hydro_force_t


def observer_gains(vp: tuple, k2: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(K_1, K_2) of §4."""
    M = vp[0]
    K2 = k2 * np.eye(6)
    K1 = (np.eye(6) + M) @ K2
    return K1, K2


@njit(cache=True)
def observer_step(dt, eta, nu, tau_c, nu_hat, nu_c_hat, K1, K2, vp):
    """Advance (nu_hat, nu_c_hat) in place by dt, given measured eta, nu and applied tau_c (body).
    (The terms as 6-tuples: no heap allocation; see liva_fsw.core.model.)"""
    M, Minv, MRB, MA, D_l, D_q, W, B, r_g, r_b, ac_sign = vp
    nu_r = _sub6(nu_hat, nu_c_hat)
    tauH = hydro_force_t(MA, D_l, D_q, nu_r, (nu[3], nu[4], nu[5]), nu_c_hat, ac_sign)   # tau_H_hat, eq. (17)
    err = _sub6(nu, nu_hat)
    C = coriolis_times_t(MRB, nu)
    g = gvect_t(W, B, eta[4], eta[3], r_g, r_b)
    Ke = mv6_t(K1, err)
    rhs = (-C[0] - g[0] + tauH[0] + tau_c[0] + Ke[0], -C[1] - g[1] + tauH[1] + tau_c[1] + Ke[1],
           -C[2] - g[2] + tauH[2] + tau_c[2] + Ke[2], -C[3] - g[3] + tauH[3] + tau_c[3] + Ke[3],
           -C[4] - g[4] + tauH[4] + tau_c[4] + Ke[4], -C[5] - g[5] + tauH[5] + tau_c[5] + Ke[5])
    nu_hat_dot = mv6_t(Minv, rhs)                                       # eq. (15)
    dc = mv6_t(K2, err)                                                 # eq. (16)
    sc = cross_t(nu[3], nu[4], nu[5], nu_c_hat[0], nu_c_hat[1], nu_c_hat[2])   # -S_c(omega) nu_c_hat (eq. 16)
    for i in range(6):
        nu_hat[i] += dt * nu_hat_dot[i]
    for i in range(3):
        nu_c_hat[i] += dt * (dc[i] - sc[i])
        nu_c_hat[i + 3] = 0.0


@njit(cache=True, inline="always")
def current_feedforward_t(nu, nu_c_hat, vp):
    """:func:`current_feedforward` as a 6-tuple."""
    M, Minv, MRB, MA, D_l, D_q, W, B, r_g, r_b, ac_sign = vp
    omega = (nu[3], nu[4], nu[5])
    with_c = hydro_force_t(MA, D_l, D_q, _sub6(nu, nu_c_hat), omega, nu_c_hat, ac_sign)
    without = hydro_force_t(MA, D_l, D_q, nu, omega, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), ac_sign)
    return (-(with_c[0] - without[0]), -(with_c[1] - without[1]), -(with_c[2] - without[2]),
            -(with_c[3] - without[3]), -(with_c[4] - without[4]), -(with_c[5] - without[5]))


@njit(cache=True)
def current_feedforward(nu, nu_c_hat, vp):
    """The body wrench that cancels what the estimated current adds to the hydrodynamic force:
    -(tau_H(nu - nu_c_hat) - tau_H(nu)) with tau_H of eq. 8/13."""
    return _arr6(current_feedforward_t(nu, nu_c_hat, vp))
