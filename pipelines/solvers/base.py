"""The problem every backend solves and the solution every backend returns.

Standard conic QP form::

    minimise    1/2 z^T P z + q^T z
    subject to  A z  = b                      (equalities)
                G z <= h                      (linear inequalities)
                ||z[idx_j]|| <= r_j           (second-order cones, Clarabel only)

Duals follow the Lagrangian ``L = f + y_eq^T (A z - b) + y_ineq^T (G z - h)
+ sum_j u_j^T (...)``, so at an optimum ``P z + q + A^T y_eq + G^T y_ineq + (cone terms)
= 0`` with ``y_ineq >= 0``. For a cone ``(r_j, z[idx_j])`` the dual ``u_j = (u0, u1)``
lies in the cone (``u0 >= ||u1||``) and enters stationarity as ``-u1`` on ``idx_j``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["QPProblem", "Solution"]


@dataclass
class QPProblem:
    """A convex QP (with optional second-order cones) in standard form.

    Attributes
    ----------
    P : ndarray, shape (nz, nz)
        Symmetric positive semi-definite.
    q : ndarray, shape (nz,)
    A, b : ndarray, shapes (ne, nz), (ne,)
    G, h : ndarray, shapes (ni, nz), (ni,)
    soc : list of (ndarray of int, float)
        ``||z[idx]|| <= radius`` constraints.
    """

    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    b: np.ndarray
    G: np.ndarray
    h: np.ndarray
    soc: list = field(default_factory=list)

    @property
    def nz(self) -> int:
        return self.P.shape[0]


@dataclass(slots=True)
class Solution:
    """What a backend found.

    Attributes
    ----------
    solver : str
    found : bool
        The backend claims an optimum.
    status : str
        The backend's own status word.
    z : ndarray or None
    y_eq, y_ineq : ndarray or None
        Duals, in the sign convention of the module docstring (None if not given).
    y_soc : list of ndarray or None
        Cone duals ``(u0, u1...)`` per cone.
    iterations : int
    solve_time_s : float
    y_stacked : ndarray or None
        ``[y_eq; y_ineq]`` in one array, where the backend has it so (saves a copy).
    """

    solver: str
    found: bool
    status: str
    z: np.ndarray | None
    y_eq: np.ndarray | None = None
    y_ineq: np.ndarray | None = None
    y_soc: list | None = None
    iterations: int = 0
    solve_time_s: float = 0.0
    y_stacked: np.ndarray | None = None
