"""The constrained HHC / blade-tracking controller (the source paper's Eqs. (3)-(8)).

With the quasi-static model ``F_{k+1} = F_k + T (gamma - gamma_k)`` the cost of Eq. (6)

    J = 1/2 [ F_{k+1}^T W_F F_{k+1} + gamma^T W_g gamma + dgamma^T W_dg dgamma ]

is, up to a constant, ``1/2 gamma^T H gamma + g^T gamma`` with

    H = T^T W_F T + W_g + W_dg,     g = T^T W_F (F_k - T gamma_k) - W_dg gamma_k.

(Eq. (7) prints the linear term inside the 1/2; the minimiser is the same once g is
scaled, and this module uses the usual ``1/2 x^T H x + g^T x``.)

Limits, per group of controls (one blade offset in tracking mode, one harmonic's
``(theta_nc, theta_ns)`` pair in HHC mode):

* ``l1``  ``|theta_nc| + |theta_ns| <= delta`` (tracking: ``|dtheta_0b| <= delta``), as the
  paper's ``x+/x-`` QP of Eqs. (4), (5), (8) (``form="xpm"``) or as four inequalities
  ``+-theta_nc +- theta_ns <= delta`` per pair (``form="four"``, the default; same answer);
* ``circle`` ``sqrt(theta_nc^2 + theta_ns^2) <= delta`` as a second-order cone (Clarabel);
* ``box`` ``|gamma_i| <= delta`` for every control.

Options beyond the paper: ``max_step`` (``|gamma_i - gamma_k,i| <= max_step``), a
minimum-adjustment L1 penalty ``lambda * sum_i |gamma_i - gamma_k,i|`` (lifted with
``t_i >= +-(gamma_i - gamma_k,i)``), and the thrust policy of tracking mode: ``hold``
constrains the predicted thrust change to zero (``T[Fz.0] dgamma = 0`` where T has a mean
Fz row, else ``sum_b dtheta_0b = 0``); ``free`` leaves it.

Every answer is verified independently of the backend that produced it
(:func:`verify`): the limits must hold to ``limit_tol`` (1e-9 deg) in gamma itself, and
the KKT conditions of the QP that was built must hold to ``kkt_tol`` (relative) — first
with the backend's own multipliers as a certificate, else with multipliers this module
fits itself (non-negative least squares on the active set). An answer that fails raises
:class:`~hhcctl.errors.SolverError` and never becomes a proposal.

Speed: :class:`Controller` builds everything that depends only on T, the weights and the
limits once, so that a step (:meth:`Controller.step`) is one product for the backend's
vectors, the backend's solve, and one product for all residuals of the verification
(rows divided by their tolerances: one maximum decides the limits, stationarity and dual
feasibility, one dot product the complementarity). That fast test is stricter than the
exact one (half the tolerances, the smallest KKT scale); an answer that does not pass it
goes to the exact test, which decides. The step's figures (predicted loads, cost, active
constraints, the verification figures) are computed when first asked for.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, field, fields

import numpy as np

from hhcctl.labels import parse_or_none
from hhcctl.errors import InputError, SolverError
from hhcctl.pipelines import defaults as _defaults
from hhcctl.pipelines.solvers.base import QPProblem, Solution
from hhcctl.pipelines.response_correction import rotate_rows
from hhcctl.pipelines.solvers import get_backend

__all__ = ["ControlSpec", "ControlResult", "ControlStep", "Controller", "solve_control", "verify",
           "amplitudes", "reduction_pct", "control_groups", "robustness", "CONSTRAINTS", "FORMS"]

CONSTRAINTS = ("l1", "circle", "box")
FORMS = ("four", "xpm")
_MAX = np.maximum.reduce
#: the fast check accepts at half the tolerances, so that rounding differences between it
#: and the exact test (which then reports the figures) can never turn an accept around
_FAST_MARGIN = 0.5


def _parse_row(label: str):
    """``(signal, order, part)``; ``(label, None, "")`` for a label not of the grammar."""
    p = parse_or_none(label)
    return (label, None, "") if p is None else p


def amplitudes(rows: list[str], F: np.ndarray) -> dict[str, float]:
    """n/rev amplitudes ``sqrt(c^2 + s^2)`` per signal from a coefficient vector.

    Keys are the signal names when all rows share one harmonic, else ``"<signal>.<n>"``;
    mean (n = 0) rows are skipped.
    """
    parts = {}
    harmonics = set()
    for label, v in zip(rows, np.asarray(F, dtype=float)):
        sig, n, cs = _parse_row(label)
        if not n:
            continue
        harmonics.add(n)
        parts.setdefault((sig, n), 0.0)
        parts[(sig, n)] += float(v) ** 2
    one = len(harmonics) == 1
    return {(sig if one else f"{sig}.{n}"): float(np.sqrt(v)) for (sig, n), v in parts.items()}


def reduction_pct(before: dict, after: dict) -> float:
    """Reduction of the mean amplitude, %: ``100 (1 - mean(after) / mean(before))``."""
    b = np.mean(list(before.values())) if before else 0.0
    a = np.mean(list(after.values())) if after else 0.0
    return float(100.0 * (1.0 - a / b)) if b > 0 else 0.0


def robustness(rows: list[str], F: np.ndarray, dF: np.ndarray, w_F=1.0) -> dict:
    """How wrong T may be for a step to still reduce the loads.

    The true response to the step is taken as the predicted change ``dF = T dgamma`` with
    every harmonic's (c, s) pair turned by a phase error phi and scaled by a gain error g
    (the model error of :mod:`hhcctl.hil.model_error`). The weighted load norm
    ``|F + g R(phi) dF|_W`` (W = the controller's W_F, mean rows 0) is below ``|F|_W``
    exactly when ``g^2 |dF|^2 + 2 g (a cos phi + b sin phi) < 0`` with ``a = F.W.dF`` and
    ``b = F.W.J dF`` (J the quarter turn), so both margins are closed-form.

    Parameters
    ----------
    rows : list of str
    F : ndarray (m,)
        Current loads.
    dF : ndarray (m,)
        Predicted change.
    w_F : float or ndarray (m,)

    Returns
    -------
    dict
        ``phase_margin_deg`` (the smallest |phi| at g = 1 at which the step stops
        reducing the loads; 0 if it does not reduce them), ``phase_interval_deg``
        ``[lo, hi]`` (every phi in it reduces), ``gain_max`` (at phi = 0 every
        ``0 < g < gain_max`` reduces), ``phase_margin_at_gain`` ``{g: deg}`` for g = 0.5,
        1.5 and ``norm``: what is compared.
    """
    F = np.asarray(F, dtype=float)
    dF = np.asarray(dF, dtype=float)
    wF = np.asarray(w_F, dtype=float)
    if wF.ndim == 0:
        wF = np.array([0.0 if not _parse_row(r)[1] else float(wF) for r in rows])
    Jd = rotate_rows(dF, rows, 90.0, 1.0)                     # (c, s) turned by +90 deg
    d2 = float(dF @ (wF * dF))
    a, b = float(F @ (wF * dF)), float(F @ (wF * Jd))
    rho = math.hypot(a, b)
    out = {"norm": "W_F-weighted load coefficients", "phase_margin_deg": 0.0,
           "phase_interval_deg": None, "gain_max": 0.0, "phase_margin_at_gain": {}}
    if d2 <= 0 or rho == 0:
        return out
    out["gain_max"] = float(max(-2.0 * a / d2, 0.0))

    def interval(g):
        c = -g * d2 / (2.0 * rho)                              # need cos(phi - phi0) < c
        if c <= -1.0:
            return None
        if c >= 1.0:
            return (-180.0, 180.0)
        phi0 = math.degrees(math.atan2(b, a))
        half = 180.0 - math.degrees(math.acos(c))             # around phi0 + 180
        centre = (phi0 + 180.0 + 180.0) % 360.0 - 180.0        # in (-180, 180]
        lo, hi = centre - half, centre + half
        if not lo < 0.0 < hi:
            return None
        return (lo, hi)

    iv = interval(1.0)
    if iv is not None:
        out["phase_interval_deg"] = [float(iv[0]), float(iv[1])]
        out["phase_margin_deg"] = float(min(-iv[0], iv[1]))
    for g in (0.5, 1.5):
        ivg = interval(g)
        out["phase_margin_at_gain"][f"{g:g}"] = 0.0 if ivg is None else float(min(-ivg[0], ivg[1]))
    return out


def control_groups(mode: str, labels: list[str]) -> list[np.ndarray]:
    """Index groups the limit applies to: single blades, or (nc, ns) pairs."""
    n = len(labels)
    if mode == "tracking":
        return [np.array([i]) for i in range(n)]
    groups, seen = [], {}
    for i, lab in enumerate(labels):
        m = re.match(r"^theta_(\d+)[cs]$", lab)
        key = m.group(1) if m else lab
        seen.setdefault(key, []).append(i)
    for key, idx in seen.items():
        groups.append(np.array(idx))
    return groups


@dataclass
class ControlSpec:
    """Everything the controller needs besides the current loads and controls.

    Attributes
    ----------
    mode : {"tracking", "hhc"}
    labels : list of str
        Control labels (n), conventions order.
    rows : list of str
        Load coefficient labels (m).
    T : ndarray, shape (m, n)
        Load units per deg.
    delta : float
        Limit, deg.
    constraint : {"l1", "circle", "box"}
    form : {"four", "xpm"}
        How the l1 limit is written.
    thrust : {"hold", "free"}
    max_step : float or None
        deg.
    min_adjust : float
        Relative L1 penalty on the change (``lambda = min_adjust * s * delta``).
    w_F : float or ndarray (m,)
        Load weights; a scalar applies to every n >= 1 row (mean rows get 0).
    w_gamma, w_dgamma : float or ndarray (n,)
        Control and increment weights (relative to s = trace(T^T W_F T)/n when
        ``weights_relative``).
    weights_relative : bool
    thrust_compensation : bool
        Only recorded in the proposal (the controller uses uncompensated offsets).
    hold : ndarray (k, n), optional
        Control directions the step must not move (``hold @ (gamma - gamma_k) = 0``):
        the unobservable directions of T under the rank rule
        (:meth:`hhcctl.pipelines.tmatrix.TMatrix.observability`). What the thrust
        equality already fixes is taken out of them.
    cautious : ndarray, shape (n, n), optional
        The cautious term ``C`` (load units^2 per deg^2, absolute): the step also pays
        ``(gamma - gamma_k)^T C (gamma - gamma_k)``, the expected extra load norm from T's
        own uncertainty, ``C = sum_i w_F,i sigma_i^2 P`` (``cov(T[i, :]) = sigma_i^2 P``):
        the control change shrinks where T is uncertain and not where it is well known.
    weight_T : ndarray, shape (m, n), optional
        The T whose ``trace(T^T W_F T) / n`` sets the weight scale s (default ``T``): the
        untruncated T when ``T`` is its rank-rule truncation, so that the control weights
        do not vanish with the directions the rank rule drops (a truncated T of rank 0
        would give s = 0).
    """

    mode: str
    labels: list
    rows: list
    T: np.ndarray
    delta: float
    constraint: str = "l1"
    form: str = "four"
    thrust: str = "hold"
    max_step: float | None = None
    min_adjust: float = 0.0
    w_F: object = 1.0
    w_gamma: object = 1.0e-4
    w_dgamma: object = 1.0e-4
    weights_relative: bool = True
    thrust_compensation: bool = False
    weight_T: np.ndarray | None = None
    cautious: np.ndarray | None = None

    @classmethod
    def from_defaults(cls, mode, labels, rows, T, delta, values=None, **overrides):
        """Build a spec with the controller defaults (optionally from a TOML dict)."""
        get = lambda k: _defaults.get(values, f"controller.{k}")  # noqa: E731
        kw = {k: get(k) for k in ("constraint", "form", "thrust", "max_step", "min_adjust",
                                  "w_F", "w_gamma", "w_dgamma", "weights_relative",
                                  "thrust_compensation")}
        kw.update({k: v for k, v in overrides.items() if v is not None})
        return cls(mode=mode, labels=list(labels), rows=list(rows),
                   T=np.asarray(T, float), delta=float(delta), **kw)


@dataclass
class ControlResult:
    """One controller answer, verified.

    Attributes
    ----------
    gamma : ndarray (n,)
        Proposed controls, deg.
    gamma_prev : ndarray (n,)
    F_prev, F_pred : ndarray (m,)
        Current and predicted load coefficients.
    thrust_change_N : float or None
        Predicted thrust change (where T has a mean Fz row).
    active : list of str
        Constraints at their bound.
    solver, status : str
    iterations : int
    solve_time_s, step_time_s : float
        Backend time; build + solve + verify time.
    verification : dict
        ``limit_violation`` (deg), ``kkt_residual`` (relative), ``method``.
    cost : float
        J of Eq. (6) at the answer.
    """

    gamma: np.ndarray
    gamma_prev: np.ndarray
    F_prev: np.ndarray
    F_pred: np.ndarray
    thrust_change_N: float | None
    active: list
    solver: str
    status: str
    iterations: int
    solve_time_s: float
    step_time_s: float
    verification: dict = field(default_factory=dict)
    cost: float = 0.0


def _diag(w, n, name):
    w = np.asarray(w, dtype=float)
    if w.ndim == 0:
        w = np.full(n, float(w))
    if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise InputError(f"{name} must be a non-negative scalar or {n} values")
    return w


def _thrust_row(rows):
    for i, lab in enumerate(rows):
        sig, n, cs = _parse_row(lab)
        if sig == "Fz" and n == 0 and cs in ("", "c"):
            return i
    return None


class Controller:
    """A controller for a fixed T, weights and limits; :meth:`step` solves for new loads.

    Everything that depends only on T, the weights and the limits is built once here: the
    QP's matrices (handed to the backend, which factorises what it can once), the affine
    map from the step's inputs ``w = [F_k; gamma_k; 1]`` to every vector a step needs, and
    the stacked matrix whose one product with ``[z; multipliers]`` gives all residuals the
    verification checks. A step is then a handful of small matrix-vector products into
    buffers the controller owns, so one Controller must not be stepped from several
    threads at once (results never share those buffers).

    Parameters
    ----------
    spec : ControlSpec
    solver : str
        Backend name (:func:`hhcctl.pipelines.solvers.available`).
    options : dict, optional
        Backend settings (None: the backend's tight defaults).
    limit_tol, kkt_tol : float
        Verification tolerances (deg; relative).
    """

    def __init__(self, spec: ControlSpec, solver: str = "clarabel", options: dict | None = None,
                 limit_tol: float = 1e-9, kkt_tol: float = 1e-6):
        self.spec = spec
        self.limit_tol, self.kkt_tol = float(limit_tol), float(kkt_tol)
        if not (self.limit_tol >= 0 and self.kkt_tol > 0):
            raise InputError("verification tolerances must be non-negative numbers")
        self._check_spec()
        self._build_template()
        self._build_fused()
        backend = get_backend(solver)
        if self.qp.soc and not backend.SUPPORTS_SOC:
            raise InputError(f"solver {solver!r} cannot impose the circle limit (a "
                             "second-order cone); use --solver clarabel")
        self.solver_name = backend.NAME
        self._session = backend.Session(self.qp, options)

    # -- construction --------------------------------------------------------------
    def _check_spec(self):
        s = self.spec
        T = np.asarray(s.T, dtype=float)
        if s.mode not in ("tracking", "hhc"):
            raise InputError(f"mode must be 'tracking' or 'hhc', got {s.mode!r}")
        if T.ndim != 2 or T.shape != (len(s.rows), len(s.labels)) or not np.all(np.isfinite(T)):
            raise InputError(f"T must be a finite {len(s.rows)} x {len(s.labels)} matrix")
        if not (np.isfinite(s.delta) and s.delta > 0):
            raise InputError(f"limit must be a positive number of degrees, got {s.delta}")
        if s.constraint not in CONSTRAINTS:
            raise InputError(f"constraint must be one of {', '.join(CONSTRAINTS)}")
        if s.form not in FORMS:
            raise InputError(f"form must be one of {', '.join(FORMS)}")
        if s.form == "xpm" and s.constraint != "l1":
            raise InputError("the x+/x- form applies to the l1 limit only")
        if s.thrust not in ("hold", "free"):
            raise InputError(f"thrust must be 'hold' or 'free', got {s.thrust!r}")
        if s.max_step is not None and not (np.isfinite(s.max_step) and s.max_step > 0):
            raise InputError(f"max step must be a positive number of degrees, got {s.max_step}")
        if not (np.isfinite(s.min_adjust) and s.min_adjust >= 0):
            raise InputError("min-adjust penalty must be >= 0")
        self.T = T

    def _build_template(self):
        s, T = self.spec, self.T
        m, n = T.shape
        groups = control_groups(s.mode, s.labels)
        self.groups = groups
        wF = np.asarray(s.w_F, dtype=float)
        if wF.ndim == 0:
            wF = np.array([0.0 if not _parse_row(r)[1] else float(wF) for r in s.rows])
        wF = _diag(wF, m, "w_F")
        M1 = T.T * wF                                         # T^T W_F, (n, m)
        TWT = M1 @ T
        Tw = T if s.weight_T is None else np.asarray(s.weight_T, dtype=float)
        if Tw.shape != T.shape or not np.all(np.isfinite(Tw)):
            raise InputError(f"weight_T must be a finite {m} x {n} matrix")
        scale = float(np.sum(wF[:, None] * Tw * Tw)) / n if s.weights_relative else 1.0
        scale = scale if scale > 0 else 1.0
        self.weight_scale = scale
        Wg = _diag(s.w_gamma, n, "w_gamma") * scale
        Wd = _diag(s.w_dgamma, n, "w_dgamma") * scale
        C = np.zeros((n, n)) if s.cautious is None else np.asarray(s.cautious, dtype=float)
        if C.shape != (n, n) or not np.all(np.isfinite(C)):
            raise InputError(f"the cautious term must be a finite {n} x {n} matrix")
        C = 0.5 * (C + C.T)
        H = TWT + np.diag(Wg + Wd) + C
        self._wF, self._Wg, self._Wd, self._C = wF, Wg, Wd, C
        self.H = H
        lam = float(s.min_adjust) * scale * s.delta
        nt = n if lam > 0 else 0
        xpm = s.form == "xpm"
        nzg = 2 * n if xpm else n
        nz = nzg + nt
        E = np.zeros((n, nz))
        E[:, :n] = np.eye(n)
        if xpm:
            E[:, n:2 * n] = -np.eye(n)
        self.E = E
        P = E.T @ H @ E
        if xpm:
            # a proximal term makes H_QP regular and picks the x+ * x- = 0 split;
            # it moves gamma by ~1e-10 relative
            P[:nzg, :nzg] += 1e-10 * scale * np.eye(nzg)
        if nt:
            # the same for the L1 lift t (solvers such as quadprog need P > 0)
            P[nzg:, nzg:] += 1e-10 * scale * np.eye(nt)
        # q = Q1 F - Q2 gamma_k + qt
        self._Q1 = E.T @ M1
        self._Q2 = E.T @ (TWT + np.diag(Wd) + C)
        self._qt = np.zeros(nz)
        self._qt[nzg:] = lam
        # inequalities: G z <= h0 + Hg gamma_k
        Grows, h0, Hg, names = [], [], [], []

        def add(row_z, h, hg, name):
            Grows.append(row_z)
            h0.append(h)
            Hg.append(hg)
            names.append(name)

        # the limits again, in gamma itself (L gamma <= d0 + Dg gamma_k), for verification
        Lrows, d0, Dg = [], [], []

        def lim(row_g, d, dg):
            Lrows.append(row_g)
            d0.append(d)
            Dg.append(dg)

        zero_n = np.zeros(n)
        soc = []
        soc_names = []
        for g in groups:
            gl = [s.labels[i] for i in g]
            gname = "limit " + ("+".join(gl) if len(g) == 1 else
                                re.sub(r"^theta_(\d+).*$", r"\1/rev", gl[0]))
            if s.constraint == "circle" and len(g) > 1:
                soc.append((g.copy(), float(s.delta)))
                soc_names.append(gname)
                continue
            if s.constraint == "l1" and len(g) > 1:
                # max over the sign patterns of sum(+-gamma_i) is sum |gamma_i|
                signs = np.array(np.meshgrid(*[[1.0, -1.0]] * len(g))).reshape(len(g), -1).T
                sign_rows = []
                for sg in signs:
                    rg = np.zeros(n)
                    rg[g] = sg
                    sign_rows.append(rg)
            else:
                sign_rows = []
                for i in g:
                    for sign in (1.0, -1.0):
                        rg = np.zeros(n)
                        rg[i] = sign
                        sign_rows.append(rg)
            for rg in sign_rows:
                lim(rg, s.delta, zero_n)
            if s.constraint == "l1" and xpm:
                row = np.zeros(nz)
                row[g] = 1.0
                row[n + g] = 1.0
                add(row, s.delta, zero_n, gname)
            else:
                for rg in sign_rows:
                    add(rg @ E, s.delta, zero_n, gname)
        if xpm:
            for i in range(nzg):
                row = np.zeros(nz)
                row[i] = -1.0
                add(row, 0.0, zero_n, "x>=0")
        if s.max_step is not None:
            for i in range(n):
                for sign in (1.0, -1.0):
                    rg = np.zeros(n)
                    rg[i] = sign
                    add(rg @ E, float(s.max_step), rg, f"step {s.labels[i]}")
                    lim(rg, float(s.max_step), rg)
        if nt:
            for i in range(n):
                for sign in (1.0, -1.0):
                    rg = np.zeros(n)
                    rg[i] = sign
                    row = rg @ E
                    row[nzg + i] = -1.0
                    add(row, 0.0, rg, "min-adjust")
        ni = len(Grows)
        G = np.array(Grows).reshape(ni, nz)
        self._h0 = np.array(h0, dtype=float)
        self._Hg = np.array(Hg).reshape(ni, n)
        self.row_names = names
        self.soc_names = soc_names
        nl = len(Lrows)
        self._L = np.array(Lrows).reshape(nl, n)
        self._d0 = np.array(d0, dtype=float)
        self._Dg = np.array(Dg).reshape(nl, n)
        # equality: thrust hold, each row scaled to a largest coefficient of 1 so that its
        # residual reads in degrees
        self.thrust_index = _thrust_row(s.rows)
        A = np.zeros((0, nz))
        self._bg = np.zeros((0, n))
        self._thrust_kind = None
        if s.thrust == "hold":
            if self.thrust_index is not None:
                a = T[self.thrust_index]
                rho = float(np.abs(a).max())
                if not rho > 0:
                    raise InputError("thrust hold: T's Fz.0 row is zero")
                a = a / rho
                A = (a @ E)[None, :]
                self._bg = a[None, :]                          # b = a . gamma_k
                self._thrust_kind = "Fz"
            elif s.mode == "tracking":
                A = (np.ones(n) @ E)[None, :]
                self._bg = np.zeros((1, n))                    # b = 0
                self._thrust_kind = "sum"
        b0 = np.zeros(A.shape[0])
        self.qp = QPProblem(P=P, q=np.zeros(nz), A=A, b=b0, G=G, h=self._h0.copy(), soc=soc)
        self._lam = lam

    def _build_fused(self):
        """The stacked matrices of a step.

        ``V = N w`` with ``w = [F_k; gamma_k; 1]`` gives, in this order (block lengths
        nz, ni, nz, ne, ni, ne, nl):  ``-q | 0 | q | b | h | -b | d``, so that ``q`` and
        ``[b; h]`` (what an active-set backend takes) are contiguous views. ``r = K u - V``
        with ``u = [z; y_eq; y_ineq; y_soc]`` then gives, block for block, the stationarity
        residual ``P z + q + A^T y_eq + G^T y_ineq - (cone terms)``, ``-y_ineq``, minus the
        stationarity residual, ``A z - b``, ``G z - h``, ``b - A z`` and ``L gamma - d``:
        the first three blocks must be <= 0 up to the KKT tolerance (|stationarity| and
        dual feasibility at once), the last four <= 0 up to the limit tolerance.

        The step's fast check multiplies ``[K, -N]`` (rows divided by their tolerance)
        with ``x = [u; w]``, so that one product and one maximum decide both tests.
        """
        qp, T = self.qp, self.T
        m, n = T.shape
        nz, ne, ni = qp.nz, qp.A.shape[0], qp.G.shape[0]
        nl = self._L.shape[0]
        nsoc = sum(len(idx) + 1 for idx, _ in qp.soc)
        nw = m + n + 1
        Nq = np.hstack([self._Q1, -self._Q2, self._qt[:, None]])
        Nb = np.hstack([np.zeros((ne, m)), self._bg, np.zeros((ne, 1))])
        Nh = np.hstack([np.zeros((ni, m)), self._Hg, self._h0[:, None]])
        Nd = np.hstack([np.zeros((nl, m)), self._Dg, self._d0[:, None]])
        N = np.vstack([-Nq, np.zeros((ni, nw)), Nq, Nb, Nh, -Nb, Nd])
        nu = nz + ne + ni + nsoc
        S = np.zeros((nz, nu))                     # stationarity rows
        S[:, :nz] = qp.P
        S[:, nz:nz + ne] = qp.A.T
        S[:, nz + ne:nz + ne + ni] = qp.G.T
        k = nz + ne + ni
        for idx, _rad in qp.soc:
            S[idx, k + 1 + np.arange(len(idx))] = -1.0
            k += len(idx) + 1
        Dy = np.zeros((ni, nu))
        Dy[:, nz + ne:nz + ne + ni] = -np.eye(ni)

        def prim(M):
            out = np.zeros((M.shape[0], nu))
            out[:, :nz] = M
            return out

        K = np.vstack([S, Dy, -S, prim(qp.A), prim(qp.G), prim(-qp.A), prim(self._L @ self.E)])
        self._N = np.ascontiguousarray(N)
        self._K = np.ascontiguousarray(K)
        self._dims = (m, n, nz, ne, ni, nl, nsoc, nu)
        self._mn, self._F_shape, self._g_shape = (m, n), (m,), (n,)
        o = 0
        sl = {}
        for name, size in (("-q", nz), ("0", ni), ("q", nz), ("b", ne), ("h", ni), ("-b", ne),
                           ("d", nl)):
            sl[name] = slice(o, o + size)
            o += size
        self._sl = sl
        self._V = np.empty(N.shape[0])
        # what the backend takes, q | b | h, from the rows of N that make them
        i0 = sl["q"].start
        self._N_solve = np.ascontiguousarray(N[i0:sl["h"].stop])
        self._V_solve = np.empty(self._N_solve.shape[0])
        self._q_view = self._V_solve[:nz]
        self._bh_view = self._V_solve[nz:]
        self._b_view = self._V_solve[nz:nz + ne]
        self._h_view = self._V_solve[nz + ne:]
        nkkt = sl["q"].stop
        # the scale of the relative KKT residual: the objective's second-order term at
        # the limits, or the gradient term |q| / sqrt(nz) where that is larger; a lower
        # bound of the usual max(1, |q|_inf, |P| |z|), so the relative test is at least as
        # strict as that one
        self._kkt_scale0 = max(1.0, float(np.abs(qp.P).max()) * self.spec.delta)
        self._inv_nz = 1.0 / nz
        self._comp_div = max(self.spec.delta, 1.0)
        # fast check: x = [u; w]; rows scaled by 1 / tolerance (KKT rows with the smallest
        # scale, so passing it implies passing the exact test), then G z - h unscaled
        self._x = np.zeros(nu + nw)
        self._x[-1] = 1.0
        self._w = self._x[nu:]
        self._fast = (self.limit_tol > 0 and not qp.soc)
        if self._fast:
            rs = np.empty(K.shape[0])
            rs[:nkkt] = 1.0 / (self.kkt_tol * self._kkt_scale0)
            rs[nkkt:] = 1.0 / self.limit_tol
            K2 = np.hstack([K, -N])
            self._K2 = np.ascontiguousarray(np.vstack([K2 * rs[:, None], K2[sl["h"]]]))
            self._r2 = np.empty(self._K2.shape[0])
            self._r2_check = self._r2[:K.shape[0]]
            self._r2_slack = self._r2[K.shape[0]:]
            self._absy = np.empty(ni)
            self._abss = np.empty(ni)
            self._y_view = self._x[nz + ne:nz + ne + ni]
            self._z_view = self._x[:nz]
            self._z_shape, self._ys_shape = (nz,), (ne + ni,)
            self._ys_view = self._x[nz:nz + ne + ni]
            self._comp_bound = _FAST_MARGIN * self.kkt_tol * self._comp_div * self._kkt_scale0
        self._nkkt = nkkt

    # -- one step ----------------------------------------------------------------------
    def _load(self, F, gamma_prev):
        m, n = self._dims[0], self._dims[1]
        if type(F) is not np.ndarray:
            F = np.asarray(F, dtype=float)
        if type(gamma_prev) is not np.ndarray:
            gamma_prev = np.asarray(gamma_prev, dtype=float)
        if F.shape != (m,) or gamma_prev.shape != (n,):
            raise InputError(f"F must have {m} and gamma {n} values")
        w = self._w
        w[:m] = F
        w[m:m + n] = gamma_prev
        np.dot(self._N_solve, w, out=self._V_solve)

    def instance(self, F: np.ndarray, gamma_prev: np.ndarray):
        """The QP vectors ``(q, h, b)`` for the current loads and controls (copies)."""
        self._load(F, gamma_prev)
        return self._q_view.copy(), self._h_view.copy(), self._b_view.copy()

    def step(self, F: np.ndarray, gamma_prev: np.ndarray) -> "ControlStep":
        """Build, solve and verify one controller step.

        Parameters
        ----------
        F : ndarray (m,)
            Current load coefficients F_k.
        gamma_prev : ndarray (n,)
            Current controls gamma_k, deg.

        Returns
        -------
        ControlStep
            The verified answer; everything beyond gamma and the solver figures
            (predicted loads, cost, active constraints, the verification figures of an
            answer that passed the fast check) is computed when first asked for.

        Raises
        ------
        InputError
            F or gamma_prev have the wrong length.
        SolverError
            The backend failed or its answer did not pass verification.
        """
        t0 = time.perf_counter()
        # (the body of _load, inline: this is the hot path)
        m, n = self._mn
        if type(F) is not np.ndarray:
            F = np.asarray(F, dtype=float)
        if type(gamma_prev) is not np.ndarray:
            gamma_prev = np.asarray(gamma_prev, dtype=float)
        if F.shape != self._F_shape or gamma_prev.shape != self._g_shape:
            raise InputError(f"F must have {m} and gamma {n} values")
        w = self._w
        w[:m] = F
        w[m:m + n] = gamma_prev
        np.dot(self._N_solve, w, out=self._V_solve)
        sol = self._session.solve(self._q_view, self._h_view, self._b_view, self._bh_view)
        report = self._fast_check(sol) if self._fast else None
        if report is None:
            report = self._certify(sol, np.dot(self._N, self._w, out=self._V))
        step_time = time.perf_counter() - t0
        return ControlStep(self, self._w.copy(), sol, report, step_time)

    # -- verification ------------------------------------------------------------------
    def _fast_check(self, sol: Solution):
        """The step's verification in one product: ``()`` if ``sol`` passes a test that
        implies the exact one (its figures are then computed on demand), else None (the
        exact test decides)."""
        z = sol.z
        if not sol.found or z is None or z.shape != self._z_shape:
            return None
        x = self._x
        y = sol.y_stacked
        if y is not None and y.shape == self._ys_shape:
            self._ys_view[:] = y
        elif sol.y_eq is not None and sol.y_ineq is not None \
                and sol.y_ineq.shape == self._y_view.shape \
                and sol.y_eq.shape == (self._dims[3],):
            nz = self._dims[2]
            x[nz:nz + self._dims[3]] = sol.y_eq
            self._y_view[:] = sol.y_ineq
        else:
            return None
        self._z_view[:] = z
        np.dot(self._K2, x, out=self._r2)
        if not _MAX(self._r2_check) <= _FAST_MARGIN:     # (NaN fails too)
            return None
        absy = np.abs(self._y_view, out=self._absy)
        if not np.dot(absy, np.abs(self._r2_slack, out=self._abss)) <= self._comp_bound:
            return None
        return ()

    def _certify(self, sol: Solution, V: np.ndarray):
        """Verify ``sol`` against the step vectors ``V`` (layout of :meth:`_build_fused`).

        Returns ``(limit_violation, kkt_residual, method)``.

        Raises
        ------
        SolverError
            No answer, a limit violated, or KKT residuals too large.
        """
        qp = self.qp
        m, n, nz, ne, ni, nl, nsoc, nu = self._dims
        z = sol.z
        name = sol.solver
        if not sol.found or z is None or np.shape(z) != (nz,):
            raise SolverError(f"{name} found no solution (status: {sol.status})")
        z = np.asarray(z, dtype=float)
        u = np.zeros(nu)
        u[:nz] = z
        have_duals = True
        if sol.y_stacked is not None and np.shape(sol.y_stacked) == (ne + ni,):
            u[nz:nz + ne + ni] = sol.y_stacked
        elif sol.y_ineq is not None and sol.y_eq is not None \
                and np.shape(sol.y_ineq) == (ni,) and np.shape(sol.y_eq) == (ne,):
            u[nz:nz + ne] = sol.y_eq
            u[nz + ne:nz + ne + ni] = sol.y_ineq
        else:
            have_duals = False
        if nsoc:
            k = nz + ne + ni
            if sol.y_soc is not None and len(sol.y_soc) == len(qp.soc):
                for (idx, _rad), ys in zip(qp.soc, sol.y_soc):
                    if np.shape(ys) != (len(idx) + 1,):
                        have_duals = False
                        break
                    u[k:k + len(idx) + 1] = ys
                    k += len(idx) + 1
            else:
                have_duals = False
        if not have_duals:
            u[nz:] = 0.0
        r = self._K @ u - V
        sl = self._sl
        # 1. limits, in gamma itself whatever the formulation (and the QP's own rows)
        lim = r[sl["b"].start:]
        viol = float(lim.max()) if lim.size else -math.inf
        if nsoc:
            gamma = self.E @ z
            for idx, rad in qp.soc:
                viol = max(viol, math.sqrt(float(gamma[idx] @ gamma[idx])) - rad)
        if not viol <= self.limit_tol:          # (NaN fails too)
            raise SolverError(f"{name}: answer violates the limits by {viol:.3g} deg "
                              f"(allowed {self.limit_tol:g}); no proposal")
        # 2. KKT of the QP that was built
        q = V[sl["q"]]
        scale = max(self._kkt_scale0, math.sqrt(float(q @ q) * self._inv_nz))
        residual, method = math.inf, "certificate"
        if have_duals:
            lin = float(r[:self._nkkt].max())       # |stationarity|, dual feasibility
            comp = float(np.abs(u[nz + ne:nz + ne + ni]) @ np.abs(r[sl["h"]]))
            k = nz + ne + ni
            for idx, rad in qp.soc:
                ys = u[k:k + len(idx) + 1]
                comp += abs(float(ys[0] * rad + ys[1:] @ z[idx]))
                lin = max(lin, math.sqrt(float(ys[1:] @ ys[1:])) - float(ys[0]))
                k += len(idx) + 1
            # sum_i |y_i s_i| bounds every product, as the per-constraint test would
            residual = max(lin, comp / self._comp_div) / scale
        if not residual <= self.kkt_tol:
            method = "fitted multipliers"
            residual = self._fitted_residual(z, V) / scale
        if not residual <= self.kkt_tol:
            raise SolverError(f"{name} reported {sol.status!r} but the answer is not optimal: "
                              f"KKT residual {residual:.3g} (allowed {self.kkt_tol:g}); "
                              "no proposal")
        return max(viol, 0.0), residual, method

    def _fitted_residual(self, z, V):
        """Stationarity residual with multipliers fitted on the active set (absolute)."""
        qp = self.qp
        grad = qp.P @ z + V[self._sl["q"]]
        slack = V[self._sl["h"]] - qp.G @ z
        act_tol = 1e-7 * max(1.0, self.spec.delta)
        act = slack <= act_tol
        cols = [qp.A.T, qp.G[act].T]
        for idx, rad in qp.soc:
            nrm = float(np.linalg.norm(z[idx]))
            if rad - nrm <= act_tol and nrm > 0:
                c = np.zeros(qp.nz)
                c[idx] = z[idx] / nrm
                cols.append(c[:, None])
        M = np.hstack(cols)
        free = np.zeros(M.shape[1], dtype=bool)
        free[:qp.A.shape[0]] = True
        mult = _nnls(M, -grad, free) if M.shape[1] else np.zeros(0)
        return float(np.max(np.abs(grad + M @ mult)))

    def active_names(self, z: np.ndarray, h: np.ndarray) -> list:
        """Constraints at their bound for the answer ``z`` (with right-hand side ``h``),
        named in gamma space."""
        qp, spec = self.qp, self.spec
        slack = h - qp.G @ z
        gamma = self.E @ z
        act_tol = 1e-7 * max(1.0, spec.delta)
        act_names = []
        for nm, sl in zip(self.row_names, slack):
            if sl <= act_tol and nm not in ("x>=0", "min-adjust") and nm not in act_names:
                act_names.append(nm)
        for (idx, rad), nm in zip(qp.soc, self.soc_names):
            if rad - float(np.linalg.norm(gamma[idx])) <= act_tol:
                act_names.append(nm)
        if spec.constraint == "l1" and spec.form == "xpm":
            # the x+/x- rows are at their bound whenever sum(x+ + x-) is; report by gamma
            act_names = [nm for nm in act_names if not nm.startswith("limit")]
            for j, g in enumerate(self.groups):
                if spec.delta - float(np.abs(gamma[g]).sum()) <= act_tol:
                    act_names.insert(j, self.row_names[j])
        if self._thrust_kind:
            act_names.append("thrust hold")
        return act_names


class ControlStep:
    """A verified controller answer, as :meth:`Controller.step` returns it.

    Has the attributes of :class:`ControlResult`; all but ``gamma``, the solver figures
    and the verification figures are computed on first access (a step on the rig's
    hot path needs none of them). Pickling gives a plain :class:`ControlResult`.
    """

    __slots__ = ("_ctrl", "_w", "_sol", "_report", "step_time_s", "_gamma", "_active")

    def __init__(self, ctrl, w, sol, report, step_time):
        self._ctrl, self._w, self._sol = ctrl, w, sol
        self._report = report            # () when the fast check passed: figures on demand
        self.step_time_s = step_time
        self._gamma = None
        self._active = None

    @property
    def gamma(self) -> np.ndarray:
        if self._gamma is None:
            self._gamma = self._ctrl.E @ self._sol.z
        return self._gamma

    @property
    def gamma_prev(self) -> np.ndarray:
        m, n = self._ctrl._dims[:2]
        return self._w[m:m + n].copy()

    @property
    def F_prev(self) -> np.ndarray:
        return self._w[:self._ctrl._dims[0]].copy()

    @property
    def F_pred(self) -> np.ndarray:
        return self.F_prev + self._ctrl.T @ (self.gamma - self.gamma_prev)

    @property
    def thrust_change_N(self):
        i = self._ctrl.thrust_index
        return None if i is None else float(self._ctrl.T[i] @ (self.gamma - self.gamma_prev))

    @property
    def active(self) -> list:
        if self._active is None:
            c = self._ctrl
            h = c._N[c._sl["h"]] @ self._w
            self._active = c.active_names(self._sol.z, h)
        return self._active

    @property
    def solver(self) -> str:
        return self._sol.solver

    @property
    def status(self) -> str:
        return self._sol.status

    @property
    def iterations(self) -> int:
        return int(self._sol.iterations)

    @property
    def solve_time_s(self) -> float:
        return float(self._sol.solve_time_s)

    @property
    def verification(self) -> dict:
        """``limit_violation`` (deg), ``kkt_residual`` (relative), ``method``."""
        if not self._report:
            c = self._ctrl
            self._report = c._certify(self._sol, c._N @ self._w)
        viol, residual, method = self._report
        return {"limit_violation": viol, "kkt_residual": residual, "method": method}

    @property
    def cost(self) -> float:
        c = self._ctrl
        F_pred, gamma = self.F_pred, self.gamma
        dg = gamma - self.gamma_prev
        return 0.5 * float(F_pred @ (c._wF * F_pred) + gamma @ (c._Wg * gamma)
                           + dg @ (c._Wd * dg) + dg @ c._C @ dg) + c._lam * float(np.abs(dg).sum())

    def to_result(self) -> ControlResult:
        """The plain (picklable) :class:`ControlResult`."""
        return ControlResult(gamma=self.gamma.copy(), gamma_prev=self.gamma_prev,
                             F_prev=self.F_prev, F_pred=self.F_pred,
                             thrust_change_N=self.thrust_change_N, active=list(self.active),
                             solver=self.solver, status=self.status,
                             iterations=self.iterations, solve_time_s=self.solve_time_s,
                             step_time_s=float(self.step_time_s),
                             verification=self.verification, cost=self.cost)

    def __reduce__(self):
        r = self.to_result()
        return (ControlResult, tuple(getattr(r, f.name) for f in fields(ControlResult)))


def _nnls(M: np.ndarray, d: np.ndarray, free: np.ndarray) -> np.ndarray:
    """min ||M x - d|| with x >= 0 except where ``free`` (Lawson-Hanson, free split)."""
    Ms = np.hstack([M, -M[:, free]])
    k = Ms.shape[1]
    x = np.zeros(k)
    Pset = np.zeros(k, dtype=bool)
    tol = 1e-12 * max(1.0, np.abs(Ms).max(initial=0.0)) * max(1.0, np.abs(d).max(initial=0.0))
    for _ in range(3 * k + 3):
        w = Ms.T @ (d - Ms @ x)
        cand = ~Pset & (w > tol)
        if not cand.any():
            break
        Pset[np.argmax(np.where(cand, w, -np.inf))] = True
        for _ in range(3 * k + 3):
            s = np.zeros(k)
            s[Pset] = np.linalg.lstsq(Ms[:, Pset], d, rcond=None)[0]
            if np.all(s[Pset] > 0):
                break
            neg = Pset & (s <= 0)
            alpha = np.min(x[neg] / np.maximum(x[neg] - s[neg], 1e-300))
            x = x + alpha * (s - x)
            Pset &= x > tol
        x = s
    out = x[:M.shape[1]].copy()
    out[free] -= x[M.shape[1]:]
    return out


def verify(ctrl: Controller, sol: Solution, q, h, b, gamma_prev):
    """Check a backend's answer independently; return ``(gamma, report)``.

    ``q, h, b`` are the QP vectors the answer is for (``ctrl.instance(F, gamma_prev)``);
    the test is the exact one of :meth:`Controller.step`.

    Raises
    ------
    SolverError
        No answer, a limit violated by more than ``limit_tol``, or KKT residuals above
        ``kkt_tol`` with the backend's multipliers and with fitted ones.
    """
    gamma_prev = np.asarray(gamma_prev, dtype=float)
    q, h, b = (np.asarray(v, dtype=float) for v in (q, h, b))
    sl = ctrl._sl
    V = np.zeros_like(ctrl._V)
    V[sl["-q"]] = -q
    V[sl["q"]] = q
    V[sl["b"]] = b
    V[sl["h"]] = h
    V[sl["-b"]] = -b
    V[sl["d"]] = ctrl._d0 + ctrl._Dg @ gamma_prev
    viol, residual, method = ctrl._certify(sol, V)
    z = np.asarray(sol.z, dtype=float)
    return ctrl.E @ z, {"limit_violation": viol, "kkt_residual": residual,
                        "method": method, "active": ctrl.active_names(z, h)}


def solve_control(spec: ControlSpec, F: np.ndarray, gamma_prev: np.ndarray,
                  solver: str = "clarabel", options: dict | None = None,
                  limit_tol: float = 1e-9, kkt_tol: float = 1e-6) -> ControlResult:
    """Build, solve and verify one controller step (see :class:`Controller`)."""
    t0 = time.perf_counter()
    res = Controller(spec, solver, options, limit_tol, kkt_tol).step(F, gamma_prev).to_result()
    res.step_time_s = time.perf_counter() - t0
    return res
