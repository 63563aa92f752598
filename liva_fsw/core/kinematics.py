"""Kinematics of the vehicle (paper §2.1, eq. 1-6), Fossen's symbols.

All functions are compiled with numba (``cache=True``) and take/return plain float64 arrays, so
the same code serves the 1 kHz simulator, the daemon and the tests (``wrap_pi`` is
``wrap_angle`` run by numpy, for arrays; conversions to and from quaternions are in
:mod:`liva_fsw.core.rotations`).

Allocation-free forms.  The ``*_t`` functions (inlined) take and return tuples of floats: numba
keeps a tuple in registers, where every small ``np.empty`` of the array forms costs a heap
allocation (about 30 ns each, and a 1 kHz tick made about a hundred of them).  The array forms
are written on top of them, so there is one definition of each equation.  The tuple forms do the
same floating-point operations in the same order as the array forms always did (sums start at
0.0 and run over the index in order, like ``mv``), so results are identical to the last bit.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from liva_fsw.core import angles as _angles


@njit(cache=True, inline="always")
def mv(A, x):
    """A x with explicit loops (numba's @ calls BLAS, whose overhead dominates at 3x3/6x6)."""
    n, m = A.shape
    out = np.empty(n)
    for i in range(n):
        acc = 0.0
        for j in range(m):
            acc += A[i, j] * x[j]
        out[i] = acc
    return out


@njit(cache=True, inline="always")
def mtv(A, x):
    """A^T x with explicit loops."""
    n, m = A.shape
    out = np.empty(m)
    for j in range(m):
        acc = 0.0
        for i in range(n):
            acc += A[i, j] * x[i]
        out[j] = acc
    return out


# -- tuple forms (inlined, allocation-free) ------------------------------------------------------
@njit(cache=True, inline="always")
def mv3_t(A, x0, x1, x2):
    """A x for a 3x3 A given as a 9-tuple (row-major) and x as three floats: ``mv``'s order."""
    return (((0.0 + A[0] * x0) + A[1] * x1) + A[2] * x2,
            ((0.0 + A[3] * x0) + A[4] * x1) + A[5] * x2,
            ((0.0 + A[6] * x0) + A[7] * x1) + A[8] * x2)


@njit(cache=True, inline="always")
def mtv3_t(A, x0, x1, x2):
    """A^T x for a 3x3 A given as a 9-tuple (row-major): ``mtv``'s order."""
    return (((0.0 + A[0] * x0) + A[3] * x1) + A[6] * x2,
            ((0.0 + A[1] * x0) + A[4] * x1) + A[7] * x2,
            ((0.0 + A[2] * x0) + A[5] * x1) + A[8] * x2)


@njit(cache=True, inline="always")
def _row6(M, i, x):
    return (((((0.0 + M[i, 0] * x[0]) + M[i, 1] * x[1]) + M[i, 2] * x[2]) + M[i, 3] * x[3])
            + M[i, 4] * x[4]) + M[i, 5] * x[5]


@njit(cache=True, inline="always")
def mv6_t(M, x):
    """M x for a (6, 6) array M and a 6-tuple x: ``mv``'s order, a 6-tuple out."""
    return (_row6(M, 0, x), _row6(M, 1, x), _row6(M, 2, x), _row6(M, 3, x), _row6(M, 4, x), _row6(M, 5, x))


@njit(cache=True, inline="always")
def cross_t(a0, a1, a2, b0, b1, b2):
    """a x b as a 3-tuple."""
    return (a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0)


@njit(cache=True, inline="always")
def Rzyx_t(phi, theta, psi):
    """R_b^n(Theta) of eq. 2 as a row-major 9-tuple (see :func:`Rzyx`)."""
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    cpsi, spsi = np.cos(psi), np.sin(psi)
    return (cpsi * cth, -spsi * cphi + cpsi * sth * sphi, spsi * sphi + cpsi * cphi * sth,
            spsi * cth, cpsi * cphi + sphi * sth * spsi, -cpsi * sphi + sth * spsi * cphi,
            -sth, cth * sphi, cth * cphi)


@njit(cache=True, inline="always")
def Tzyx_t(phi, theta):
    """T_Theta(Theta) of eq. 4 as a row-major 9-tuple (see :func:`Tzyx`)."""
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    return (1.0, sphi * sth / cth, cphi * sth / cth,
            0.0, cphi, -sphi,
            0.0, sphi / cth, cphi / cth)


@njit(cache=True, inline="always")
def Tzyx_inv_t(phi, theta):
    """T_Theta^-1 as a row-major 9-tuple (see :func:`Tzyx_inv`)."""
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    return (1.0, 0.0, -sth,
            0.0, cphi, cth * sphi,
            0.0, -sphi, cth * cphi)


@njit(cache=True, inline="always")
def eta_dot_t(eta, nu):
    """eq. 5, eta_dot = J(eta) nu, for 6-tuples (or arrays) in, a 6-tuple out."""
    R = Rzyx_t(eta[3], eta[4], eta[5])
    T = Tzyx_t(eta[3], eta[4])
    a = mv3_t(R, nu[0], nu[1], nu[2])
    b = mv3_t(T, nu[3], nu[4], nu[5])
    return (a[0], a[1], a[2], b[0], b[1], b[2])


@njit(cache=True)
def Smtrx(a):
    """Skew-symmetric cross-product matrix S(a), S(a) b = a x b (eq. 11)."""
    S = np.zeros((3, 3))
    S[0, 1] = -a[2]
    S[0, 2] = a[1]
    S[1, 0] = a[2]
    S[1, 2] = -a[0]
    S[2, 0] = -a[1]
    S[2, 1] = a[0]
    return S


@njit(cache=True)
def cross(a, b):
    out = np.empty(3)
    out[0], out[1], out[2] = cross_t(a[0], a[1], a[2], b[0], b[1], b[2])
    return out


@njit(cache=True)
def Rzyx(phi, theta, psi):
    """R_b^n(Theta), the body -> NED rotation of eq. 2 (zyx convention)."""
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    cpsi, spsi = np.cos(psi), np.sin(psi)
    R = np.empty((3, 3))
    R[0, 0] = cpsi * cth
    R[0, 1] = -spsi * cphi + cpsi * sth * sphi
    R[0, 2] = spsi * sphi + cpsi * cphi * sth
    R[1, 0] = spsi * cth
    R[1, 1] = cpsi * cphi + sphi * sth * spsi
    R[1, 2] = -cpsi * sphi + sth * spsi * cphi
    R[2, 0] = -sth
    R[2, 1] = cth * sphi
    R[2, 2] = cth * cphi
    return R


@njit(cache=True)
def Tzyx(phi, theta):
    """T_Theta(Theta), body rates -> Euler-angle rates (eq. 4).  Singular at theta = +-pi/2."""
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    T = np.empty((3, 3))
    T[0, 0] = 1.0
    T[0, 1] = sphi * sth / cth
    T[0, 2] = cphi * sth / cth
    T[1, 0] = 0.0
    T[1, 1] = cphi
    T[1, 2] = -sphi
    T[2, 0] = 0.0
    T[2, 1] = sphi / cth
    T[2, 2] = cphi / cth
    return T


@njit(cache=True)
def Tzyx_inv(phi, theta):
    """T_Theta^-1: Euler-angle rates -> body rates."""
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    Ti = np.empty((3, 3))
    Ti[0, 0] = 1.0
    Ti[0, 1] = 0.0
    Ti[0, 2] = -sth
    Ti[1, 0] = 0.0
    Ti[1, 1] = cphi
    Ti[1, 2] = cth * sphi
    Ti[2, 0] = 0.0
    Ti[2, 1] = -sphi
    Ti[2, 2] = cth * cphi
    return Ti


@njit(cache=True)
def J(eta):
    """J(eta) = diag(R_b^n, T_Theta) (eq. 5-6): eta_dot = J(eta) nu."""
    out = np.zeros((6, 6))
    out[:3, :3] = Rzyx(eta[3], eta[4], eta[5])
    out[3:, 3:] = Tzyx(eta[3], eta[4])
    return out


@njit(cache=True)
def eta_dot(eta, nu):
    """eq. 5: eta_dot = J(eta) nu, without forming J."""
    out = np.empty(6)
    out[0], out[1], out[2], out[3], out[4], out[5] = eta_dot_t(eta, nu)
    return out


@njit(cache=True)
def nu_from_eta_dot(eta, etad):
    """nu = J(eta)^-1 eta_dot."""
    out = np.empty(6)
    out[0], out[1], out[2], out[3], out[4], out[5] = nu_from_eta_dot_t(eta, etad)
    return out


@njit(cache=True, inline="always")
def nu_from_eta_dot_t(eta, etad):
    """:func:`nu_from_eta_dot` with a 6-tuple out."""
    a = mtv3_t(Rzyx_t(eta[3], eta[4], eta[5]), etad[0], etad[1], etad[2])
    b = mv3_t(Tzyx_inv_t(eta[3], eta[4]), etad[3], etad[4], etad[5])
    return (a[0], a[1], a[2], b[0], b[1], b[2])


@njit(cache=True)
def body_to_eta_force(eta, tau_b):
    """tau_eta = J(eta)^-T tau_b: a body wrench as generalised force in eta coordinates."""
    out = np.empty(6)
    out[0], out[1], out[2], out[3], out[4], out[5] = body_to_eta_force_t(eta, tau_b)
    return out


@njit(cache=True, inline="always")
def body_to_eta_force_t(eta, tau_b):
    """:func:`body_to_eta_force` with a 6-tuple out."""
    a = mv3_t(Rzyx_t(eta[3], eta[4], eta[5]), tau_b[0], tau_b[1], tau_b[2])
    b = mtv3_t(Tzyx_inv_t(eta[3], eta[4]), tau_b[3], tau_b[4], tau_b[5])
    return (a[0], a[1], a[2], b[0], b[1], b[2])


@njit(cache=True)
def eta_to_body_force(eta, tau_eta):
    """tau_b = J(eta)^T tau_eta: a generalised force in eta coordinates as a body wrench."""
    out = np.empty(6)
    out[0], out[1], out[2], out[3], out[4], out[5] = eta_to_body_force_t(eta, tau_eta)
    return out


@njit(cache=True, inline="always")
def eta_to_body_force_t(eta, tau_eta):
    """:func:`eta_to_body_force` with a 6-tuple out."""
    a = mtv3_t(Rzyx_t(eta[3], eta[4], eta[5]), tau_eta[0], tau_eta[1], tau_eta[2])
    b = mtv3_t(Tzyx_t(eta[3], eta[4]), tau_eta[3], tau_eta[4], tau_eta[5])
    return (a[0], a[1], a[2], b[0], b[1], b[2])


wrap_angle = njit(cache=True, inline="always")(_angles.wrap)
wrap_angle.__doc__ = """Wrap an angle to [-pi, pi) (compiled, for the kernels; liva_fsw.core.angles.wrap)."""
wrap_pi = _angles.wrap_pi        # :func:`wrap_angle`'s own arithmetic, run by numpy (no compiler needed)
