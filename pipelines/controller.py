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
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field

import numpy as np

from hhcctl.errors import InputError, SolverError
from hhcctl.pipelines import defaults as _defaults
from hhcctl.pipelines.solvers.base import QPProblem, Solution

__all__ = ["ControlSpec", "ControlResult", "Controller", "solve_control", "verify",
           "amplitudes", "reduction_pct", "control_groups", "CONSTRAINTS", "FORMS"]

CONSTRAINTS = ("l1", "circle", "box")
FORMS = ("four", "xpm")
_ROW = re.compile(r"^(?P<sig>[^.]+)\.(?P<n>\d+)(?P<cs>[cs]?)$")


def _parse_row(label: str):
    m = _ROW.match(label)
    if not m:
        return label, None, ""
    return m["sig"], int(m["n"]), m["cs"]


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
        from hhcctl.pipelines.solvers import get_backend

        self.spec = spec
        self.limit_tol, self.kkt_tol = float(limit_tol), float(kkt_tol)
        self._check_spec()
        self._build_template()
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
        scale = float(np.trace(TWT)) / n if s.weights_relative else 1.0
        scale = scale if scale > 0 else 1.0
        self.weight_scale = scale
        Wg = _diag(s.w_gamma, n, "w_gamma") * scale
        Wd = _diag(s.w_dgamma, n, "w_dgamma") * scale
        H = TWT + np.diag(Wg + Wd)
        self._wF, self._Wg, self._Wd = wF, Wg, Wd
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
        self._Q2 = E.T @ (TWT + np.diag(Wd))
        self._qt = np.zeros(nz)
        self._qt[nzg:] = lam
        # inequalities: G z <= h0 + Hg gamma_k
        Grows, h0, Hg, names = [], [], [], []

        def add(row_z, h, hg, name):
            Grows.append(row_z)
            h0.append(h)
            Hg.append(hg)
            names.append(name)

        zero_n = np.zeros(n)
        soc = []
        soc_names = []
        for g in groups:
            gl = [s.labels[i] for i in g]
            gname = "limit " + ("+".join(gl) if len(g) == 1 else
                                re.sub(r"^theta_(\d+).*$", r"\1/rev", gl[0]))
            if s.constraint == "l1" and xpm:
                row = np.zeros(nz)
                row[g] = 1.0
                row[n + g] = 1.0
                add(row, s.delta, zero_n, gname)
            elif s.constraint == "circle" and len(g) > 1:
                soc.append((g.copy(), float(s.delta)))
                soc_names.append(gname)
            elif s.constraint == "l1" and len(g) > 1:
                signs = np.array(np.meshgrid(*[[1.0, -1.0]] * len(g))).reshape(len(g), -1).T
                for sg in signs:
                    rg = np.zeros(n)
                    rg[g] = sg
                    add(rg @ E, s.delta, zero_n, gname)
            else:
                for i in g:
                    for sign in (1.0, -1.0):
                        rg = np.zeros(n)
                        rg[i] = sign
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
        # equality: thrust hold
        self.thrust_index = _thrust_row(s.rows)
        A = np.zeros((0, nz))
        self._bg = np.zeros((0, n))
        self._thrust_kind = None
        if s.thrust == "hold":
            if self.thrust_index is not None:
                a = T[self.thrust_index]
                A = (a @ E)[None, :]
                self._bg = a[None, :]                          # b = a . gamma_k
                self._thrust_kind = "Fz"
            elif s.mode == "tracking":
                A = (np.ones(n) @ E)[None, :]
                self._bg = np.zeros((1, n))                    # b = 0
                self._thrust_kind = "sum"
        b0 = np.zeros(A.shape[0])
        self._steps_h = bool(np.any(self._Hg))
        self.qp = QPProblem(P=P, q=np.zeros(nz), A=A, b=b0, G=G, h=self._h0.copy(), soc=soc)
        # stacked matrices for the verification's one-shot residuals
        self._KT = np.hstack([A.T, G.T])
        self._limit_mat = np.zeros((n, len(groups)))
        for j, g in enumerate(groups):
            self._limit_mat[g, j] = 1.0
        self._lam = lam

    # -- one step ----------------------------------------------------------------------
    def instance(self, F: np.ndarray, gamma_prev: np.ndarray):
        """The QP vectors ``(q, h, b)`` for the current loads and controls."""
        q = self._Q1 @ F - self._Q2 @ gamma_prev + self._qt
        h = self._h0 + self._Hg @ gamma_prev if self._steps_h else self._h0
        b = self._bg @ gamma_prev
        return q, h, b

    def step(self, F: np.ndarray, gamma_prev: np.ndarray) -> ControlResult:
        """Build, solve and verify one controller step.

        Parameters
        ----------
        F : ndarray (m,)
            Current load coefficients F_k.
        gamma_prev : ndarray (n,)
            Current controls gamma_k, deg.

        Raises
        ------
        SolverError
            The backend failed or its answer did not pass verification.
        """
        t0 = time.perf_counter()
        F = np.asarray(F, dtype=float)
        gamma_prev = np.asarray(gamma_prev, dtype=float)
        if F.shape != (self.T.shape[0],) or gamma_prev.shape != (self.T.shape[1],):
            raise InputError(f"F must have {self.T.shape[0]} and gamma {self.T.shape[1]} values")
        q, h, b = self.instance(F, gamma_prev)
        sol = self._session.solve(q, h, b)
        gamma, check = verify(self, sol, q, h, b, gamma_prev)
        step_time = time.perf_counter() - t0
        dg = gamma - gamma_prev
        F_pred = F + self.T @ dg
        thrust = None if self.thrust_index is None else float(self.T[self.thrust_index] @ dg)
        cost = 0.5 * float(F_pred @ (self._wF * F_pred) + gamma @ (self._Wg * gamma)
                           + dg @ (self._Wd * dg)) + self._lam * float(np.abs(dg).sum())
        return ControlResult(gamma=gamma, gamma_prev=gamma_prev, F_prev=F, F_pred=F_pred,
                             thrust_change_N=thrust, active=check.pop("active"),
                             solver=sol.solver, status=sol.status, iterations=sol.iterations,
                             solve_time_s=sol.solve_time_s, step_time_s=step_time,
                             verification=check, cost=cost)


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

    Raises
    ------
    SolverError
        No answer, a limit violated by more than ``limit_tol``, or KKT residuals above
        ``kkt_tol`` with the backend's multipliers and with fitted ones.
    """
    spec, qp = ctrl.spec, ctrl.qp
    name = sol.solver
    if not sol.found or sol.z is None or sol.z.shape != (qp.nz,) \
            or not np.all(np.isfinite(sol.z)):
        raise SolverError(f"{name} found no solution (status: {sol.status})")
    z = sol.z
    gamma = ctrl.E @ z
    delta = spec.delta
    # 1. limits, in gamma itself, whatever the formulation
    if spec.constraint == "box":
        viol = float(np.max(np.abs(gamma)) - delta)
    elif spec.constraint == "circle":
        viol = float(np.max(np.sqrt((gamma ** 2) @ ctrl._limit_mat)) - delta)
    else:
        viol = float(np.max(np.abs(gamma) @ ctrl._limit_mat) - delta)
    if spec.max_step is not None:
        viol = max(viol, float(np.max(np.abs(gamma - gamma_prev) - spec.max_step)))
    if qp.A.shape[0]:
        viol = max(viol, float(np.max(np.abs(qp.A @ z - b)
                                      / np.maximum(1.0, np.abs(qp.A).max(axis=1)))))
    if viol > ctrl.limit_tol:
        raise SolverError(f"{name}: answer violates the limits by {viol:.3g} deg "
                          f"(allowed {ctrl.limit_tol:g}); no proposal")
    # 2. KKT of the QP that was built
    slack = h - qp.G @ z
    grad = qp.P @ z + q
    scale = max(1.0, float(np.abs(q).max(initial=0.0)),
                float(np.abs(qp.P).max()) * max(delta, float(np.abs(z).max(initial=0.0))))
    act_tol = 1e-7 * max(1.0, delta)
    residual, method = np.inf, "certificate"
    if sol.y_ineq is not None and sol.y_eq is not None \
            and sol.y_ineq.shape == slack.shape and sol.y_eq.shape == b.shape \
            and (not qp.soc or sol.y_soc is not None):
        r = grad + ctrl._KT @ np.concatenate([sol.y_eq, sol.y_ineq])
        comp = float(np.max(np.abs(sol.y_ineq * slack), initial=0.0))
        dual_inf = float(max(0.0, -np.min(sol.y_ineq, initial=0.0)))
        for (idx, rad), u in zip(qp.soc, sol.y_soc or []):
            r[idx] -= u[1:]
            comp = max(comp, abs(float(u[0] * rad + u[1:] @ z[idx])))
            dual_inf = max(dual_inf, float(np.linalg.norm(u[1:]) - u[0]))
        residual = max(float(np.max(np.abs(r))), comp / max(delta, 1.0), dual_inf) / scale
    if not residual <= ctrl.kkt_tol:
        method = "fitted multipliers"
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
        residual = float(np.max(np.abs(grad + M @ mult))) / scale
    if not residual <= ctrl.kkt_tol:
        raise SolverError(f"{name} reported {sol.status!r} but the answer is not optimal: "
                          f"KKT residual {residual:.3g} (allowed {ctrl.kkt_tol:g}); "
                          "no proposal")
    # active constraints, named in gamma space
    act_names = []
    for nm, sl in zip(ctrl.row_names, slack):
        if sl <= act_tol and nm not in ("x>=0", "min-adjust") and nm not in act_names:
            act_names.append(nm)
    for (idx, rad), nm in zip(qp.soc, ctrl.soc_names):
        if rad - float(np.linalg.norm(z[idx])) <= act_tol:
            act_names.append(nm)
    if spec.constraint == "l1" and spec.form == "xpm":
        # the x+/x- rows are at their bound whenever sum(x+ + x-) is; report by gamma
        act_names = [nm for nm in act_names if not nm.startswith("limit")]
        for j, g in enumerate(ctrl.groups):
            if delta - float(np.abs(gamma[g]).sum()) <= act_tol:
                act_names.insert(j, ctrl.row_names[j])
    if ctrl._thrust_kind:
        act_names.append("thrust hold")
    return gamma, {"limit_violation": max(viol, 0.0), "kkt_residual": residual,
                   "method": method, "active": act_names}


def solve_control(spec: ControlSpec, F: np.ndarray, gamma_prev: np.ndarray,
                  solver: str = "clarabel", options: dict | None = None,
                  limit_tol: float = 1e-9, kkt_tol: float = 1e-6) -> ControlResult:
    """Build, solve and verify one controller step (see :class:`Controller`)."""
    t0 = time.perf_counter()
    res = Controller(spec, solver, options, limit_tol, kkt_tol).step(F, gamma_prev)
    res.step_time_s = time.perf_counter() - t0
    return res
