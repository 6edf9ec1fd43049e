"""Pitt-Peters dynamic inflow: three inflow states driven by thrust, roll and pitch moment.

The induced inflow over the disc is ``lambda_i(x, psi) = l0 + ls x sin psi + lc x cos psi``
(x = r/R, down positive), governed by (Pitt and Peters 1981; Peters and HaQuang 1988;
Leishman, *Principles of Helicopter Aerodynamics*, ch. 10; Johnson, *Helicopter Theory*,
ch. 10)::

    [M] d/dpsi [l0, ls, lc] + [L]^-1 [l0, ls, lc] = [C_T, C_R, C_P]

with the apparent-mass matrix ``M = diag(128/(75 pi), 16/(45 pi), 16/(45 pi))`` (Pitt and
Peters 1981; Peters and HaQuang 1988 eq. 4, signs of the moment terms aside) and the
gain matrix ``L = Lt diag(1/V_T, 1/V, 1/V)``::

    Lt = [[1/2,                  0,               15 pi/64 tan(chi/2)],
          [0,                    4/(1 + sin a),   0                  ],
          [15 pi/64 tan(chi/2),  0,               4 sin a/(1 + sin a)]]

``V_T = sqrt(mu^2 + lambda^2)``, ``V = (mu^2 + lambda (lambda + l0)) / V_T`` (mass-flow
parameter), ``sin a = lambda / V_T``, ``tan(chi/2) = sqrt((1 - sin a)/(1 + sin a))``.
``C_R`` is the aerodynamic rolling moment coefficient positive with more lift on the
advancing side (psi = 90 deg) and ``C_P`` the pitching moment positive with more lift
over the rear of the disc (psi = 0), both over rho A (Omega R)^2 R; with these signs the
off-diagonal gains are positive (more lift where the inflow is larger). In hover Lt gives
momentum theory, ``l0 = C_T / (2 lambda)``.

The rotor's periodic solution uses the steady form (``[L]^-1 lambda = C``: the states
are constant in the fixed frame for a steadily loaded rotor; the N_b/rev fluctuation of
the disc loading is left out, as in a quasi-steady Pitt-Peters trim). The apparent mass
enters nothing the plant computes: its transient after a control change is the actuator
slew and the first flap mode's decay (``hil/plant.py``), and the inflow follows the
loads without lag. :func:`time_constants` gives the inflow's own time constants, the
size of what that leaves out (docs/plant.md, "Plant dynamics").
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["gain_matrix", "apparent_mass", "time_constants", "steady_inflow"]


def apparent_mass() -> np.ndarray:
    """Pitt-Peters apparent-mass matrix M (dimensionless)."""
    return np.diag([128.0 / (75.0 * math.pi), 16.0 / (45.0 * math.pi), 16.0 / (45.0 * math.pi)])


def gain_matrix(mu: float, lam_total, lam0):
    """L at advance ratio mu, total inflow ratio lambda and mean induced inflow l0.

    Accepts complex lambda (complex-step derivatives pass through).
    """
    vt = np.sqrt(mu ** 2 + lam_total ** 2)
    v = (mu ** 2 + lam_total * (lam_total + lam0)) / vt
    sa = lam_total / vt
    t = np.sqrt((1.0 - sa) / (1.0 + sa))
    k = 15.0 * math.pi / 64.0 * t
    lt = np.array([[0.5, 0.0, k], [0.0, 4.0 / (1.0 + sa), 0.0], [k, 0.0, 4.0 * sa / (1.0 + sa)]],
                  dtype=np.result_type(lam_total, float))
    return lt * np.array([1.0 / vt, 1.0 / v, 1.0 / v])[None, :]


def time_constants(mu: float, lam_total: float, lam0: float) -> np.ndarray:
    """Time constants of the three inflow states, rad of azimuth (eigenvalues of M L).

    From ``M lambda' + L^-1 lambda = C``: the modes of ``lambda' = -(M L)^-1 lambda`` decay
    with time constants equal to the eigenvalues of ``M L``. In hover ``L`` is diagonal and
    they are ``128/(75 pi) / (2 lambda)`` and ``16/(45 pi) / lambda`` (twice).
    """
    ev = np.linalg.eigvals(apparent_mass() @ gain_matrix(mu, lam_total, lam0))
    return np.sort(np.abs(ev.real))[::-1]


def steady_inflow(mu: float, lam_fs: float, coefficients, lam0_guess: float):
    """Residual form of the steady Pitt-Peters inflow: r(states) for given coefficients.

    Parameters
    ----------
    coefficients : array (3,)
        (C_T, C_R, C_P) computed at the current states.
    lam0_guess : complex or float
        The states' l0 (enters V_T and V).

    Returns
    -------
    ndarray (3,)
        The states L C that the coefficients call for.
    """
    lam_total = lam_fs + lam0_guess
    return gain_matrix(mu, lam_total, lam0_guess) @ np.asarray(coefficients)
