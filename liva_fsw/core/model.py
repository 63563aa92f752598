"""The 6-DOF vehicle model with ocean current (paper §2.2, eq. 7-14), Fossen's symbols.

    M nu_dot + C_RB(nu) nu = -C_A(nu_r) nu_r - D(nu_r) nu_r - g(eta) + A_c(nu_c^b) nu_r + tau_c   (13)
    M = M_A + M_RB                                                                             (14)

with nu_r = nu - nu_c^b, nu_c^b the current in the body frame (eq. 9-10).

The A_c term, corrected.  The added-mass force acts on the relative acceleration:
M_A nu_r_dot = M_A nu_dot - M_A nu_c_dot, and for a constant, irrotational NED current the
body-frame current turns with the body, nu_c_dot = -S_c(omega) nu_c^b (eq. 11-12).  Moving
M_A nu_c_dot to the right-hand side gives

    A_c(nu_c^b) nu_r := -M_A S_c(omega) nu_c^b          (this code, by default)

The paper prints +M_A S_c(omega) nu_c^b; that sign is kept only behind the explicit option
``[model] paper_ac_sign = true`` (vehicle file, or a scenario's ``[model]``) for reproducing its
equations.  The check: a neutrally buoyant body (W = B, r_g = 0) carried exactly by a constant
current while it yaws keeps a constant NED velocity, nu_lin_dot = -omega x nu_c^b, with zero
hydrodynamic force (tests/test_core_model_current.py); with the paper's sign it is off by
2 M_A/(m + M_A) |omega x nu_c^b| per axis.

The parameters travel through the compiled kernels as one tuple ``vp`` built by
:meth:`RigidBodyParams.pack`:  ``(M, Minv, M_RB, M_A, D_l, D_q, W, B, r_g, r_b, ac_sign)``, with
``ac_sign`` = -1.0 (the corrected A_c) or +1.0 (the paper's).

The compiled terms come twice: ``*_t`` (inlined, 6-tuples in and out, no heap allocation: what
the plant's RK4 and the observer run every step) and the array forms on top of them (tests,
tools), so each equation has one definition (see liva_fsw.core.kinematics, "Allocation-free
forms": same operations in the same order, the same digits).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from liva_fsw.core.config import Section
from liva_fsw.core.constants import DOF_NAMES  # noqa: F401  (the model's axes: i in x .. psi, eq. 20)
from liva_fsw.core.kinematics import Rzyx_t, Smtrx, cross_t, eta_dot_t, mtv3_t, mv, mv6_t

ADDED_MASS_KEYS = ("X_udot", "Y_vdot", "Z_wdot", "K_pdot", "M_qdot", "N_rdot")
LINEAR_DAMPING_KEYS = ("X_u", "Y_v", "Z_w", "K_p", "M_q", "N_r")
QUADRATIC_DAMPING_KEYS = ("X_uu", "Y_vv", "Z_ww", "K_pp", "M_qq", "N_rr")


@dataclass(frozen=True)
class RigidBodyParams:
    """Table 1 of the paper in SI units, signs as printed (hydrodynamic derivatives < 0)."""

    mass_kg: float
    weight_n: float
    buoyancy_n: float
    r_g_m: np.ndarray
    r_b_m: np.ndarray
    inertia_kg_m2: np.ndarray
    added_mass: np.ndarray          # X_udot .. N_rdot
    linear_damping: np.ndarray      # X_u .. N_r
    quadratic_damping: np.ndarray   # X_uu .. N_rr
    #: the paper's printed sign of A_c (eq. 13, +M_A S_c nu_c^b) instead of the corrected one
    #: (-M_A S_c nu_c^b); only for reproducing the paper's equations (module docstring)
    paper_ac_sign: bool = False

    @classmethod
    def from_section(cls, doc: Section) -> "RigidBodyParams":
        rb = doc.sub("rigid_body")
        am, ld, qd = doc.sub("added_mass"), doc.sub("linear_damping"), doc.sub("quadratic_damping")
        mdl = doc.sub("model", {})
        return cls(
            mass_kg=rb.number("mass_kg", lo=0, lo_open=True, hi=10000.0),
            weight_n=rb.number("weight_n", lo=0, lo_open=True, hi=1e5),
            buoyancy_n=rb.number("buoyancy_n", lo=0, lo_open=True, hi=1e5),
            r_g_m=rb.vector("r_g_m", 3, lo=-1, hi=1),
            r_b_m=rb.vector("r_b_m", 3, lo=-1, hi=1),
            inertia_kg_m2=rb.vector("inertia_kg_m2", 3, lo=1e-6, hi=1e4),
            added_mass=np.array([am.number(k, lo=-1e5, hi=0.0) for k in ADDED_MASS_KEYS]),
            linear_damping=np.array([ld.number(k, lo=-1e5, hi=0.0) for k in LINEAR_DAMPING_KEYS]),
            quadratic_damping=np.array([qd.number(k, lo=-1e5, hi=0.0) for k in QUADRATIC_DAMPING_KEYS]),
            paper_ac_sign=mdl.boolean("paper_ac_sign", False),
        )

    def M_RB(self) -> np.ndarray:
        """Rigid-body mass matrix about the body origin CO (inertia taken about CO)."""
        m = self.mass_kg
        S = np.array(Smtrx(self.r_g_m))
        M = np.zeros((6, 6))
        M[:3, :3] = m * np.eye(3)
        M[:3, 3:] = -m * S
        M[3:, :3] = m * S
        M[3:, 3:] = np.diag(self.inertia_kg_m2)
        return M

    def M_A(self) -> np.ndarray:
        """Added mass M_A = -diag(X_udot, Y_vdot, Z_wdot, K_pdot, M_qdot, N_rdot)."""
        return -np.diag(self.added_mass)

    def M(self) -> np.ndarray:
        """eq. 14."""
        return self.M_RB() + self.M_A()

    @property
    def ac_sign(self) -> float:
        """The sign of M_A S_c(omega) nu_c^b on eq. 13's right-hand side: -1 (corrected), +1 (paper)."""
        return 1.0 if self.paper_ac_sign else -1.0

    def pack(self) -> tuple:
        """Arrays for the compiled kernels."""
        M = self.M()
        return (M, np.linalg.inv(M), self.M_RB(), self.M_A(), -self.linear_damping.copy(),
                -self.quadratic_damping.copy(), float(self.weight_n), float(self.buoyancy_n),
                self.r_g_m.copy(), self.r_b_m.copy(), self.ac_sign)

    def scaled(self, factors: dict[str, np.ndarray]) -> "RigidBodyParams":
        """A copy with some parameter arrays multiplied element-wise (model uncertainty)."""
        kw = {k: getattr(self, k) * np.asarray(v) for k, v in factors.items()}
        return replace(self, **kw)


@njit(cache=True, inline="always")
def coriolis_times_t(M, nu):
    """C(nu) nu for the Kirchhoff-form Coriolis matrix of a 6x6 mass matrix (Fossen's m2c):

        C(nu) = [[0, -S(M11 nu1 + M12 nu2)], [-S(M11 nu1 + M12 nu2), -S(M21 nu1 + M22 nu2)]]

    which is skew-symmetric; computed as the product without forming C (6-tuples)."""
    Mn = mv6_t(M, nu)
    c0 = cross_t(nu[3], nu[4], nu[5], Mn[0], Mn[1], Mn[2])
    c1 = cross_t(nu[0], nu[1], nu[2], Mn[0], Mn[1], Mn[2])
    c2 = cross_t(nu[3], nu[4], nu[5], Mn[3], Mn[4], Mn[5])
    return (c0[0], c0[1], c0[2], c1[0] + c2[0], c1[1] + c2[1], c1[2] + c2[2])


@njit(cache=True)
def coriolis_times(M, nu):
    """C(nu) nu (:func:`coriolis_times_t`) as an array."""
    return _arr6(coriolis_times_t(M, nu))


@njit(cache=True, inline="always")
def _arr6(x):
    out = np.empty(6)
    out[0], out[1], out[2], out[3], out[4], out[5] = x
    return out


@njit(cache=True)
def coriolis_matrix(M, nu):
    """C(nu) itself (for tests of skew-symmetry)."""
    Mn = mv(M, nu)
    a = Mn[:3]
    b = Mn[3:]
    C = np.zeros((6, 6))
    C[:3, 3:] = -Smtrx(a)
    C[3:, :3] = -Smtrx(a)
    C[3:, 3:] = -Smtrx(b)
    return C


@njit(cache=True, inline="always")
def damping_times_t(D_l, D_q, nu_r):
    """D(nu_r) nu_r with linear + quadratic diagonal damping (D_l, D_q > 0), 6-tuple out."""
    return (D_l[0] * nu_r[0] + D_q[0] * abs(nu_r[0]) * nu_r[0], D_l[1] * nu_r[1] + D_q[1] * abs(nu_r[1]) * nu_r[1],
            D_l[2] * nu_r[2] + D_q[2] * abs(nu_r[2]) * nu_r[2], D_l[3] * nu_r[3] + D_q[3] * abs(nu_r[3]) * nu_r[3],
            D_l[4] * nu_r[4] + D_q[4] * abs(nu_r[4]) * nu_r[4], D_l[5] * nu_r[5] + D_q[5] * abs(nu_r[5]) * nu_r[5])


@njit(cache=True)
def damping_times(D_l, D_q, nu_r):
    """D(nu_r) nu_r with linear + quadratic diagonal damping (D_l, D_q > 0)."""
    return _arr6(damping_times_t(D_l, D_q, nu_r))


@njit(cache=True, inline="always")
def gvect_t(W, B, theta, phi, r_g, r_b):
    """Restoring forces and moments g(eta) (Fossen eq. 4.6), for weight W at r_g, buoyancy B at
    r_b, as a 6-tuple."""
    sth, cth = np.sin(theta), np.cos(theta)
    sphi, cphi = np.sin(phi), np.cos(phi)
    return ((W - B) * sth,
            -(W - B) * cth * sphi,
            -(W - B) * cth * cphi,
            -(r_g[1] * W - r_b[1] * B) * cth * cphi + (r_g[2] * W - r_b[2] * B) * cth * sphi,
            (r_g[2] * W - r_b[2] * B) * sth + (r_g[0] * W - r_b[0] * B) * cth * cphi,
            -(r_g[0] * W - r_b[0] * B) * cth * sphi - (r_g[1] * W - r_b[1] * B) * sth)


@njit(cache=True)
def gvect(W, B, theta, phi, r_g, r_b):
    """Restoring forces and moments g(eta) (Fossen eq. 4.6), for weight W at r_g, buoyancy B at r_b."""
    return _arr6(gvect_t(W, B, theta, phi, r_g, r_b))


@njit(cache=True, inline="always")
def current_body_t(eta, v_c_n):
    """nu_c^b (eq. 10) as a 6-tuple (see :func:`current_body`)."""
    a = mtv3_t(Rzyx_t(eta[3], eta[4], eta[5]), v_c_n[0], v_c_n[1], v_c_n[2])
    return (a[0], a[1], a[2], 0.0, 0.0, 0.0)


@njit(cache=True)
def current_body(eta, v_c_n):
    """nu_c^b (eq. 10): the NED current (linear part, eq. 9) seen in the body frame.

    The paper writes diag[R_b^n, 0] nu_c^n; since R_b^n maps body -> NED, the NED -> body map is
    its transpose, which is what is used here.
    """
    return _arr6(current_body_t(eta, v_c_n))


@njit(cache=True)
def current_body_rows(eta, v_c_n):
    """:func:`current_body` of every row: poses (n, 6) and NED currents (n, 3) -> (n, 6)."""
    out = np.zeros((eta.shape[0], 6))
    for k in range(eta.shape[0]):
        out[k] = current_body(eta[k], v_c_n[k])
    return out


@njit(cache=True)
def current_ned(V_c, alpha_c, beta_c):
    """eq. 9: the irrotational current from speed V_c, angle of attack alpha_c, sideslip beta_c."""
    out = np.empty(3)
    out[0] = V_c * np.cos(alpha_c) * np.cos(beta_c)
    out[1] = V_c * np.sin(beta_c)
    out[2] = V_c * np.sin(alpha_c) * np.cos(beta_c)
    return out


@njit(cache=True, inline="always")
def hydro_force_t(MA, D_l, D_q, nu_r, omega, nu_c_b, ac_sign):
    """tau_H's current-dependent part: -C_A(nu_r) nu_r - D(nu_r) nu_r + A_c(nu_c^b) nu_r (eq. 8, 13),
    6-tuples (``omega``: 3 floats, ``nu_c_b``: its first 3 are used).

    A_c(nu_c^b) nu_r := ac_sign M_A S_c(omega) nu_c^b, S_c = diag(S(omega), 0) (eq. 12), with
    ac_sign = -1 (corrected: M_A nu_r_dot = M_A nu_dot - M_A nu_c_dot, nu_c_dot = -S_c nu_c^b) or
    +1 (the paper's printed sign).
    """
    s = cross_t(omega[0], omega[1], omega[2], nu_c_b[0], nu_c_b[1], nu_c_b[2])   # S_c(omega) nu_c^b, eq. (11)-(12)
    a = mv6_t(MA, (ac_sign * s[0], ac_sign * s[1], ac_sign * s[2], 0.0, 0.0, 0.0))
    C = coriolis_times_t(MA, nu_r)
    D = damping_times_t(D_l, D_q, nu_r)
    return (-C[0] - D[0] + a[0], -C[1] - D[1] + a[1], -C[2] - D[2] + a[2],
            -C[3] - D[3] + a[3], -C[4] - D[4] + a[4], -C[5] - D[5] + a[5])       # eq. (8), (13)


@njit(cache=True)
def hydro_force(MA, D_l, D_q, nu_r, omega, nu_c_b, ac_sign=-1.0):
    """tau_H's current-dependent part: -C_A(nu_r) nu_r - D(nu_r) nu_r + A_c(nu_c^b) nu_r (eq. 8, 13).

    A_c(nu_c^b) nu_r := ac_sign M_A S_c(omega) nu_c^b, S_c = diag(S(omega), 0) (eq. 12); ac_sign
    -1 is the corrected sign, +1 the paper's (:func:`hydro_force_t`).
    """
    return _arr6(hydro_force_t(MA, D_l, D_q, nu_r, omega, nu_c_b, ac_sign))


@njit(cache=True, inline="always")
def _sub6(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2], a[3] - b[3], a[4] - b[4], a[5] - b[5])


@njit(cache=True, inline="always")
def nu_dot_t(eta, nu, v_c_n, tau, vp):
    """Body acceleration from eq. 13 (tau = tau_c + any external wrench, body frame), 6-tuples."""
    M, Minv, MRB, MA, D_l, D_q, W, B, r_g, r_b, ac_sign = vp
    nu_c_b = current_body_t(eta, v_c_n)                # eq. (10)
    nu_r = _sub6(nu, nu_c_b)
    # eq. (13): M nu_dot = -C_RB(nu) nu - C_A(nu_r) nu_r - D(nu_r) nu_r - g(eta) + A_c(nu_c^b) nu_r + tau,
    # A_c(nu_c^b) nu_r = -M_A S_c(omega) nu_c^b (corrected sign; ac_sign = +1: the paper's)
    C = coriolis_times_t(MRB, nu)
    H = hydro_force_t(MA, D_l, D_q, nu_r, (nu[3], nu[4], nu[5]), nu_c_b, ac_sign)
    g = gvect_t(W, B, eta[4], eta[3], r_g, r_b)
    rhs = (-C[0] + H[0] - g[0] + tau[0], -C[1] + H[1] - g[1] + tau[1], -C[2] + H[2] - g[2] + tau[2],
           -C[3] + H[3] - g[3] + tau[3], -C[4] + H[4] - g[4] + tau[4], -C[5] + H[5] - g[5] + tau[5])
    return mv6_t(Minv, rhs)                            # M = M_A + M_RB, eq. (14)


@njit(cache=True)
def nu_dot(eta, nu, v_c_n, tau, vp):
    """Body acceleration from eq. 13 (tau = tau_c + any external wrench, body frame)."""
    return _arr6(nu_dot_t(eta, nu, v_c_n, tau, vp))


@njit(cache=True, inline="always")
def _axpy6(x, a, y):
    return (x[0] + a * y[0], x[1] + a * y[1], x[2] + a * y[2], x[3] + a * y[3], x[4] + a * y[4], x[5] + a * y[5])


@njit(cache=True, inline="always")
def _rk4_sum6(x, a, k1, k2, k3, k4):
    return (x[0] + a * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]), x[1] + a * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
            x[2] + a * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]), x[3] + a * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]),
            x[4] + a * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4]), x[5] + a * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5]))


@njit(cache=True, inline="always")
def rk4_step_t(eta, nu, v_c_n, tau, vp, dt):
    """One classical Runge-Kutta step of eq. 5 + eq. 13 (tau held over the step), 6-tuples in and
    out: (eta_new, nu_new)."""
    h = 0.5 * dt
    k1e = eta_dot_t(eta, nu)                   # eq. (5)
    k1n = nu_dot_t(eta, nu, v_c_n, tau, vp)    # eq. (13)
    e2 = _axpy6(eta, h, k1e)
    n2 = _axpy6(nu, h, k1n)
    k2e = eta_dot_t(e2, n2)
    k2n = nu_dot_t(e2, n2, v_c_n, tau, vp)
    e3 = _axpy6(eta, h, k2e)
    n3 = _axpy6(nu, h, k2n)
    k3e = eta_dot_t(e3, n3)
    k3n = nu_dot_t(e3, n3, v_c_n, tau, vp)
    e4 = _axpy6(eta, dt, k3e)
    n4 = _axpy6(nu, dt, k3n)
    k4e = eta_dot_t(e4, n4)
    k4n = nu_dot_t(e4, n4, v_c_n, tau, vp)
    s = dt / 6.0
    return _rk4_sum6(eta, s, k1e, k2e, k3e, k4e), _rk4_sum6(nu, s, k1n, k2n, k3n, k4n)


@njit(cache=True)
def rk4_step(eta, nu, v_c_n, tau, vp, dt):
    """One classical Runge-Kutta step of eq. 5 + eq. 13 (tau held over the step)."""
    e, n = rk4_step_t(eta, nu, v_c_n, tau, vp, dt)
    return _arr6(e), _arr6(n)


def kinetic_energy(vp: tuple, nu: np.ndarray) -> float:
    """0.5 nu^T M nu (the energy the unforced vehicle must lose in still water)."""
    return 0.5 * float(nu @ vp[0] @ nu)
