"""Offline identification of the transfer matrix T from recordings (docs/tmatrix.md).

Each recording is one identification point: gamma from its header ``controls``
(tracking: ``offsets_deg``; HHC: ``hhc_deg`` 2..5 as ``2c, 2s, 3c, 3s, 4c, 4s, 5c, 5s``),
F from the steady-state harmonic analysis of the chosen signals and harmonics. Recordings
that are not steady are left out and named; the rest are ordered by recording time
(``start_utc``, then the first revolution's ``t_pulse``) and identified by recursive least
squares on increments (Eq. (2)) or batch least squares with an intercept.

A refusal explains itself: how many recordings were left out as not steady and why
(:func:`explain_unsteady`: the drifting pairs, wander too slow for the recording length,
a transient that never settles, and mains pickup found across the recordings), before
any excitation count. ``allow_unsteady`` uses them anyway and says so in the quality
figures (``warnings``).

Before anything is fitted, the excitation is checked: the centred control matrix must
have full column rank (relative singular value above ``rank_tol``), else the request is
refused with the columns that cannot be identified and why.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass

import numpy as np

from hhcctl.errors import InputError, RefusedError
from hhcctl.pipelines import defaults as _defaults
from hhcctl.atomic_files import file_sha256
from hhcctl.controls import control_labels, gamma_from_controls
from hhcctl.pipelines.tmatrix import TMatrix

__all__ = ["identify", "identify_points", "update_tmatrix", "update_with_points",
           "update_on_step", "StepUpdate", "row_labels", "default_signals",
           "check_excitation", "explain_unsteady", "IdentificationPoint"]


def row_labels(signals, harmonics) -> list[str]:
    """Load coefficient labels: per signal, per harmonic, cosine then sine (n = 0: mean)."""
    out = []
    for sig in signals:
        for n in harmonics:
            out += [f"{sig}.0"] if n == 0 else [f"{sig}.{n}c", f"{sig}.{n}s"]
    return out


def default_signals(mode: str) -> list[str]:
    """Signals identified when none are named: Z1..Z4 (tracking), hub Fx, Fy, Fz, Mx (HHC)."""
    return ["Z1", "Z2", "Z3", "Z4"] if mode == "tracking" else ["Fx", "Fy", "Fz", "Mx"]


@dataclass
class IdentificationPoint:
    """One recording's (gamma, F) pair."""

    file: str
    sha256: str
    start_utc: str
    t_pulse_ns: int
    gamma: np.ndarray
    F: np.ndarray
    variance: np.ndarray
    steady: bool
    reason: str
    controls: dict
    test_point: str | None
    units: dict
    rotor_hz: float
    settling: int = 0
    revolutions: int = 0
    ess_min: float = float("nan")
    interference: list = None
    line_tests: list = None


def _load_points(files, mode, signals, harmonics, hub, rows, settle="auto"):
    from hhcctl.pipelines.analysis import analyze

    # hub loads among the signals resolve by name
    points = [identification_point(analyze(f, harmonics=tuple(harmonics), signals=list(signals),
                                           settle=settle), f, mode, rows) for f in files]
    # recording time: ISO 8601 UTC strings sort chronologically when normalised
    points.sort(key=_time_order)
    return points


def identification_point(res, path, mode: str, rows) -> IdentificationPoint:
    """The identification point of a recording from its analysis (no second analysis).

    Parameters
    ----------
    res : AnalysisResult
        The recording's analysis, covering ``rows``; its steady verdict is the point's.
    path : str or Path
        The recording (its sha256 is taken here).
    mode : {"tracking", "hhc"}
    rows : list of str
        Row labels (``"Z1.1c"``, ...).
    """
    gamma = gamma_from_controls(res.controls, mode, str(path), None)
    reason = "" if res.steady else "not steady: " + "; ".join(res.unsteady())
    return IdentificationPoint(
        file=str(path), sha256=file_sha256(path), start_utc=str(res.start_utc),
        t_pulse_ns=int(res.first_t_pulse_ns), gamma=gamma, F=res.vector(rows),
        variance=res.variance(rows), steady=bool(res.steady), reason=reason,
        controls=res.controls, test_point=res.test_point, units=res.units,
        rotor_hz=float(res.rotor_hz), settling=int(res.settling),
        revolutions=int(res.revolutions_used),
        ess_min=float(np.nanmin(res.ess)) if res.ess is not None and res.ess.size else float("nan"),
        interference=list(res.interference), line_tests=list(res.line_tests))


def _time_order(p: IdentificationPoint):
    return (_utc_key(p.start_utc), p.t_pulse_ns)


def _utc_key(s: str):
    try:
        return _dt.datetime.fromisoformat(s.replace("Z", "+00:00")).timestamp()
    except ValueError:
        return float("inf")


def check_excitation(gamma: np.ndarray, labels: list[str], rank_tol: float = 1e-6) -> dict:
    """Check that the points identify every column; return the excitation figures.

    Parameters
    ----------
    gamma : ndarray, shape (N, n)
    labels : list of str
    rank_tol : float
        Smallest accepted ratio of the smallest to the largest singular value.

    Returns
    -------
    dict
        ``singular_values`` (deg), ``condition``.

    Raises
    ------
    RefusedError
        Naming the columns that cannot be identified and why.
    """
    N, n = gamma.shape
    if N < n + 1:
        raise RefusedError(f"insufficient excitation: {N} points cannot identify the {n} "
                           f"columns {', '.join(labels)} plus the intercept (need at least "
                           f"{n + 1})")
    Gc = gamma - gamma.mean(axis=0)
    _, s, Vt = np.linalg.svd(Gc, full_matrices=True)
    smax = s[0] if s.size else 0.0
    weak = [k for k in range(n) if k >= s.size or s[k] <= rank_tol * max(smax, 1e-300)]
    if weak:
        null = Vt[weak]                                        # unexcited directions
        involved = [labels[j] for j in range(n) if np.abs(null[:, j]).max() > 1e-3]
        still = [labels[j] for j in range(n) if np.ptp(gamma[:, j]) == 0.0]
        why = []
        if still:
            why.append(f"{', '.join(still)} never moved")
        for v in null[:2]:
            v = v / np.abs(v).max()
            terms = " ".join(f"{c:+.2f}*{lab}" for c, lab in zip(v, labels) if abs(c) > 1e-3)
            why.append(f"no point moves along {terms}")
        if len(null) > 2:
            why.append(f"({len(null)} unexcited directions in all)")
        if np.allclose(gamma.sum(axis=1), gamma.sum(axis=1)[0]) and n > 1:
            why.append("the offsets always sum to the same value (zero-sum points never "
                       "excite the collective direction)")
        raise RefusedError(f"insufficient excitation: columns {', '.join(involved)} are not "
                           f"identifiable from {N} points: " + "; ".join(why))
    cond = float(s[0] / s[n - 1])
    return {"singular_values": [float(v) for v in s[:n]], "condition": cond}


def _deleted_residual_scores(batch, F, noise_floor):
    """The move-line check: externally studentised residual of each point, max over rows.

    Point j's residual is measured against the spread of the fit without it
    (``s_(j)^2 = ((N-p) s^2 - e_j^2 / (1-h_j)) / (N-p-1)``), so an outlier cannot hide
    by inflating the spread it is judged against. The spread is floored at the measured
    noise floor and at 1e-3 of the row's variation (quantisation of noise-free data).
    """
    N = F.shape[0]
    dof = batch.dof
    if dof < 2:
        return np.zeros(N)
    e = batch.residuals
    one_h = np.clip(1.0 - batch.leverage, 1e-12, None)[:, None]
    s2 = np.sum(e ** 2, axis=0) / dof
    s2_del = (dof * s2[None, :] - e ** 2 / one_h) / (dof - 1)
    floor = np.maximum(noise_floor, 1e-3 * np.std(F, axis=0))
    floor = np.maximum(floor, 1e-12)
    t = np.abs(e) / np.sqrt(np.maximum(s2_del, floor[None, :] ** 2) * one_h)
    return np.max(t, axis=1)


def identify_points(gamma, F, variance, labels, rows, *, method="batch", forgetting=1.0,
                    p0=1e6, rls_form="textbook", weighted=False, outlier_threshold=4.0,
                    drop_outliers=False, rank_tol=1e-6):
    """Identify T from ordered (gamma, F) pairs; return ``(T, F0, se, P, noise_var, quality,
    kept, (P_aug, sse, weight))``. See :func:`identify` for the parameters."""
    from hhcctl.pipelines.batch_ls import batch_identify
    from hhcctl.pipelines.rls import rls_identify

    if method not in ("rls", "batch"):
        raise InputError(f"method must be 'rls' or 'batch', got {method!r}")
    kept = np.arange(gamma.shape[0])
    dropped: list[int] = []
    for attempt in range(2):
        g, f, v = gamma[kept], F[kept], variance[kept]
        exc = check_excitation(g, labels, rank_tol)
        batch = batch_identify(g, f, v, weighted=weighted)
        noise_floor = np.sqrt(np.mean(v, axis=0))
        score = _deleted_residual_scores(batch, f, noise_floor)
        outliers = [int(kept[j]) for j in np.flatnonzero(score > outlier_threshold)]
        if drop_outliers and outliers and attempt == 0:
            dropped = outliers
            kept = np.array([j for j in kept if j not in outliers])
            continue
        break
    if method == "batch":
        T, F0, se = batch.T, batch.F0, batch.std_error
        P = batch.cov_unscaled[0][1:, 1:] if not weighted else None
        noise_var = batch.sigma2
        resid = batch.residuals
    else:
        r = rls_identify(g, f, forgetting=forgetting, p0=p0, form=rls_form)
        T, P = r.T, r.P
        F0 = np.mean(f - g @ T.T, axis=0)
        resid = f - F0 - g @ T.T
        dof = max(g.shape[0] - g.shape[1] - 1, 1)
        noise_var = np.sum(resid ** 2, axis=0) / dof
        se = np.sqrt(np.maximum(np.outer(noise_var, np.diag(P)), 0.0))
    quality = {
        **exc,
        "points_used": int(len(kept)),
        "residual_rms": {lab: float(x) for lab, x in zip(rows, np.sqrt(np.mean(resid ** 2, 0)))},
        "noise_floor": {lab: float(x) for lab, x in zip(rows, noise_floor)},
        "loo_rms": {lab: float(x) for lab, x in
                    zip(rows, np.sqrt(np.nanmean(batch.loo_residuals ** 2, axis=0)))},
        "outlier_threshold": float(outlier_threshold),
        "outlier_scores": [float(x) for x in score],
        "outliers": outliers if not dropped else dropped,
        "outliers_dropped": bool(dropped),
    }
    # what RLS continues from (identify --prior, the loop's update): the unweighted
    # information of the points used, intercept first
    X = np.hstack([np.ones((g.shape[0], 1)), g])
    prior = (np.linalg.inv(X.T @ X), np.sum(resid ** 2, axis=0), float(g.shape[0]))
    return T, F0, se, P, noise_var, quality, kept, prior


def _short(path: str) -> str:
    from pathlib import Path

    return Path(path).name


def _pickup_causes(points, harmonics, alpha: float = 0.01) -> list[str]:
    """Mains lines present across the recordings (Fisher's combination of the line tests).

    One recording of a few dozen revolutions may not show a 4 N line beside a wandering
    order, but every recording of a campaign carries it: the nominal-frequency p-values
    of every recording and channel are combined (-2 sum ln p ~ chi^2 with 2k degrees of
    freedom under "no line"), Bonferroni over the lines tested.
    """
    from scipy.special import chdtrc

    from hhcctl.pipelines.harmonics import tone_leakage

    by_freq: dict = {}
    for p in points:
        for lt in p.line_tests or []:
            by_freq.setdefault(lt["freq_hz"], []).append((p, lt))
    if not by_freq:
        return []
    out = []
    for f_hz, items in sorted(by_freq.items()):
        pv = np.array([v for _, lt in items for v in lt["p_value"].values()], float)
        pv = np.clip(pv[np.isfinite(pv)], 1e-300, 1.0)
        if pv.size == 0:
            continue
        combined = float(chdtrc(2 * pv.size, -2.0 * np.log(pv).sum()))
        if combined > alpha / len(by_freq):
            continue
        # Every recording's estimate, not only the significant ones (those are biased up).
        amps = {}
        for _, lt in items:
            for ch, a in lt["amplitude"].items():
                if a > 0:
                    amps.setdefault(ch, []).append(a)
        found = sum(any(abs(t.freq_hz - f_hz) < 0.5 for t in p.interference or [])
                    for p, _ in items)
        if amps:
            med = {ch: float(np.median(v)) for ch, v in amps.items()}
            amp = float(np.median(list(med.values())))
            f_rev = f_hz / np.nanmean([p.rotor_hz for p, _ in items])
            err = []
            for n in harmonics:
                if n == 0:
                    continue
                c, s = tone_leakage(f_rev, [n], 64, 2048, amp, 0.0)
                err.append(f"{float(np.sqrt(np.mean(c ** 2 + s ** 2))):.2g} into {n}/rev")
            where = (f"amplitude about {amp:.2g} (median over {', '.join(sorted(med))}; "
                     f"{min(med.values()):.2g} to {max(med.values()):.2g})")
            puts = f", puts {'; '.join(err)} per revolution" if err else ""
        else:
            where, puts = "", ""
        out.append(f"{f_hz:g} Hz pickup across the recordings (combined p {combined:.1e}"
                   f"{'; found alone in ' + str(found) + ' of ' + str(len(items)) if found else ''})"
                   f"{': ' + where if where else ''}{puts}")
    return out


def explain_unsteady(points, harmonics=(1,)) -> str:
    """Why recordings were left out, in one line for a refusal or a warning.

    E.g. ``"10 of 11 not steady: TP001.tdx: Z1 1/rev drifts 42 N (43 se); ...; causes:
    slow wander ... ; 50 Hz pickup ..."``. Empty when every recording is steady.
    """
    bad = [p for p in points if not p.steady]
    if not bad:
        return ""
    parts = [f"{len(bad)} of {len(points)} not steady: "
             + "; ".join(f"{_short(p.file)}: {p.reason.removeprefix('not steady: ')}"
                         for p in bad)]
    causes = []
    slow = [p for p in bad if "too slowly to judge" in p.reason]
    if slow:
        from hhcctl.pipelines.stationarity import defaults as st

        tau = max(p.revolutions / p.ess_min for p in slow if p.ess_min > 0)
        causes.append(f"slow wander in {len(slow)} of them (correlated over ~{tau:.0f} "
                      f"revolutions, as the hall's recirculation does): record at least "
                      f"{int(np.ceil(st.MIN_ESS * tau))} revolutions per point")
    never = [p for p in bad if "does not settle" in p.reason]
    if never:
        causes.append(f"{len(never)} never settle within the recording: record longer after "
                      "the control change, or give --settle N")
    causes += _pickup_causes(points, harmonics)
    if causes:
        parts.append("causes: " + "; ".join(causes))
    return "; ".join(parts)


def identify(files, mode: str, signals=None, harmonics=(1,), hub: bool = False, *,
             method: str | None = None, forgetting: float | None = None,
             p0: float | None = None, rls_form: str | None = None,
             weighted: bool | None = None, columns: int | None = None,
             outlier_threshold: float | None = None, drop_outliers: bool | None = None,
             rank_tol: float | None = None, defaults: dict | None = None,
             points: list | None = None, settle="auto",
             allow_unsteady: bool = False) -> TMatrix:
    """Identify T from recordings.

    Parameters
    ----------
    files : sequence of path
        Recordings (``.tdx`` or ``.mcap``), one identification point each; ignored when
        ``points`` is given.
    mode : {"tracking", "hhc"}
    signals : list of str, optional
        Default ``Z1..Z4`` (tracking) or ``Fx, Fy, Fz, Mx`` (HHC, hub loads).
    harmonics : sequence of int
        Orders n of the rows (default 1; the paper's HHC uses 4).
    hub : bool
        Hub loads from the balance calibration (implied for Fx..My signals in HHC mode).
    method : {"rls", "batch"}
    forgetting, p0, rls_form
        RLS settings (alpha, P0 = p0 * I, "textbook" | "printed").
    weighted : bool
        Batch: weight by the measured coefficient variance.
    columns : int
        Fixed T width; unpopulated columns are padded (the paper's 8x8). 0: no padding.
    outlier_threshold : float
        Externally studentised residual (the fit without the point) that flags an outlier.
    drop_outliers : bool
        Refit without the flagged points.
    rank_tol : float
        Excitation rank tolerance.
    defaults : dict, optional
        From :func:`hhcctl.pipelines.defaults.load_defaults`.
    points : list of IdentificationPoint, optional
        Points already built (e.g. from a campaign table,
        :func:`hhcctl.campaign.table.identification_points`) for the same signals and
        harmonics, instead of analysing ``files``.
    settle : {"auto", "none"} or int
        Settling transient of each recording (see :func:`hhcctl.pipelines.analysis.analyze`).
    allow_unsteady : bool
        Use recordings that are not steady too; ``quality["warnings"]`` says which and why.

    Returns
    -------
    TMatrix

    Raises
    ------
    InputError
        Bad files or arguments.
    RefusedError
        Too few steady recordings, insufficient excitation, mixed thrust compensation.
    """
    def get(k, v):
        return _defaults.check_setting(f"identification.{k}",
                                       _defaults.get(defaults, f"identification.{k}") if v is None else v)

    method, forgetting, p0 = get("method", method), get("forgetting", forgetting), get("p0", p0)
    rls_form, weighted = get("rls_form", rls_form), get("weighted", weighted)
    columns, rank_tol = get("columns", columns), get("rank_tol", rank_tol)
    outlier_threshold = get("outlier_threshold", outlier_threshold)
    drop_outliers = get("drop_outliers", drop_outliers)
    if mode not in ("tracking", "hhc"):
        raise InputError(f"mode must be 'tracking' or 'hhc', got {mode!r}")
    if not files and not points:
        raise InputError("no recordings given")
    harmonics = [int(h) for h in harmonics]
    if not harmonics or any(h < 0 for h in harmonics):
        raise InputError(f"bad harmonics {harmonics}")
    if signals is None:
        signals = default_signals(mode)
        hub = hub or mode == "hhc"
    signals = list(signals)
    rows = row_labels(signals, harmonics)
    if points is None:
        points = _load_points(files, mode, signals, harmonics, hub, rows, settle)
    else:
        points = sorted(points, key=_time_order)
    sizes = {p.gamma.size for p in points}
    if len(sizes) != 1:
        raise InputError("recordings disagree on the number of controls (blades): "
                         + ", ".join(f"{p.file}: {p.gamma.size}" for p in points))
    n = sizes.pop()
    labels = control_labels(mode, n) if mode == "tracking" else control_labels(mode)
    if columns and columns < n:
        raise InputError(f"--columns {columns} is narrower than the {n} controls")
    why = explain_unsteady(points, harmonics)
    used = points if allow_unsteady else [p for p in points if p.steady]
    comps = {bool(p.controls.get("thrust_compensation", False)) for p in used}
    if len(comps) > 1:
        raise RefusedError("recordings mix thrust compensation on and off; the transfer "
                           "matrix differs between the two, identify each set on its own")
    if not used:
        # every file named in full, then the causes
        raise RefusedError("no steady recording (" + why + "); files: "
                           + ", ".join(p.file for p in points))
    gamma = np.array([p.gamma for p in used])
    F = np.array([p.F for p in used])
    var = np.array([p.variance for p in used])
    try:
        T, F0, se, P, noise_var, quality, kept, (P_aug, sse, weight) = identify_points(
            gamma, F, var, labels, rows, method=method, forgetting=forgetting, p0=p0,
            rls_form=rls_form, weighted=weighted, outlier_threshold=outlier_threshold,
            drop_outliers=drop_outliers, rank_tol=rank_tol)
    except RefusedError as exc:
        if why and not allow_unsteady:
            # what was dropped comes first: it is why the excitation falls short
            raise RefusedError(f"{why}; then {exc.reason}", exc.path) from None
        raise
    quality["warnings"] = ([f"used recordings that are not steady (--allow-unsteady): {why}"]
                           if allow_unsteady and why else [])
    quality["settling"] = {p.file: p.settling for p in points if p.settling}
    quality["outliers"] = [used[j].file for j in quality["outliers"]]
    quality["outlier_scores"] = {used[j].file: s for j, s in
                                 zip(kept, quality["outlier_scores"])}
    quality["excluded"] = [{"path": p.file, "reason": p.reason} for p in points
                           if not p.steady and not allow_unsteady]
    ncols = max(columns or 0, n)
    pad = ncols - n
    all_cols = labels + [f"unused_{k}" for k in range(n + 1, ncols + 1)]
    Tfull = np.hstack([T, np.full((len(rows), pad), np.nan)])
    sefull = np.hstack([se, np.full((len(rows), pad), np.nan)])
    kept_files = {used[j].file for j in kept}
    unit_of = lambda lab: used[0].units.get(lab.split(".")[0], "")  # noqa: E731
    first = used[0]
    op = {
        "test_points": sorted({p.test_point for p in used if p.test_point}),
        "theta0_deg": first.controls.get("theta0_deg"),
        "theta1c_deg": first.controls.get("theta1c_deg"),
        "theta1s_deg": first.controls.get("theta1s_deg"),
        "thrust_compensation": bool(first.controls.get("thrust_compensation", False)),
        "rotor_hz": float(np.nanmean([p.rotor_hz for p in used])),
        "first_start_utc": used[0].start_utc,
        "last_start_utc": used[-1].start_utc,
    }
    params = {"harmonics": harmonics, "signals": signals, "hub": bool(hub),
              "rank_tol": rank_tol, "outlier_threshold": outlier_threshold,
              "drop_outliers": bool(drop_outliers)}
    if method == "rls":
        params.update(forgetting=forgetting, p0=p0, form=rls_form, order="start_utc, t_pulse")
    else:
        params.update(weighted=bool(weighted), intercept=True)
    tm = TMatrix(
        mode=mode, rows=rows, columns=all_cols, populated=[True] * n + [False] * pad,
        T=Tfull, F0=F0, std_error=sefull, P=P, noise_var=noise_var, P_aug=P_aug, sse=sse,
        weight=weight, units={"rows": {r: unit_of(r) for r in rows}, "columns": "deg",
               "T": {r: f"{unit_of(r)}/deg" for r in rows}},
        signals=signals, harmonics=harmonics, hub=bool(hub), n_blades=n if mode == "tracking"
        else 4, operating_point=op, method=method, parameters=params,
        inputs=[{"path": p.file, "sha256": p.sha256, "start_utc": p.start_utc,
                 "steady": p.steady, "used": p.file in kept_files,
                 "gamma_deg": [float(x) for x in p.gamma],
                 **({"reason": p.reason} if p.reason else {})} for p in points],
        quality=quality,
        created_utc=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")
        .replace("+00:00", "Z"))
    # the rank T resolves as identified: a later T (updated, or read back) that resolves
    # fewer directions is refused by the controller (proposal.check_resolves)
    obs = tm.observability()
    tm.quality["rank"] = {"effective_rank": int(obs.rank), "snr_min": float(obs.snr_min)}
    return tm


def update_with_points(prior: TMatrix, gamma, F, inputs=(), *, forgetting: float | None = None,
                       rls_form: str | None = None, defaults: dict | None = None) -> TMatrix:
    """Continue RLS (Eq. (2)) from a prior T with new points, in memory.

    Parameters
    ----------
    prior : TMatrix
        The T to start from: its T, F0 and intercept covariance ``P_aug``
        (:meth:`TMatrix.prior_state`).
    gamma : ndarray, shape (N, n)
        New control vectors, deg, in time order.
    F : ndarray, shape (N, m)
        Loads measured at them, in the prior's row order.
    inputs : sequence of dict
        ``{path, sha256, start_utc, ...}`` of each new point, appended to the history.
    forgetting : float, optional
        alpha (default ``identification.prior_forgetting``).
    rls_form : {"textbook", "printed"}, optional
    defaults : dict, optional

    Returns
    -------
    TMatrix
        A new T (``method`` ``"rls-update"``), ``inputs`` = the prior's plus the new ones
        (each new one with its a-priori residual RMS), ``parameters.updates`` the history
        of updates.
    """
    from hhcctl.pipelines.rls import rls_continue

    alpha = _defaults.get(defaults, "identification.prior_forgetting") if forgetting is None \
        else float(forgetting)
    form = _defaults.get(defaults, "identification.rls_form") if rls_form is None else rls_form
    T0, F00, P0, sse0, w0 = prior.prior_state()
    gamma = np.atleast_2d(np.asarray(gamma, dtype=float))
    F = np.atleast_2d(np.asarray(F, dtype=float))
    r = rls_continue(T0, F00, P0, gamma, F, forgetting=alpha, form=form, sse=sse0, weight=w0)
    m, n = r.T.shape
    dof = max(r.weight - n - 1, 1.0)
    noise_var = r.sse / dof
    se = np.sqrt(np.maximum(np.outer(noise_var, np.diag(r.P)[1:]), 0.0))
    pop = np.asarray(prior.populated, dtype=bool)
    Tfull = np.full_like(prior.T, np.nan)
    Tfull[:, pop] = r.T
    sefull = np.full_like(prior.T, np.nan)
    sefull[:, pop] = se
    inputs = list(inputs) or [{} for _ in range(gamma.shape[0])]
    if len(inputs) != gamma.shape[0]:
        raise InputError(f"{len(inputs)} input records for {gamma.shape[0]} points")
    new_inputs = [{**dict(i), "used": True, "steady": i.get("steady", True),
                   "gamma_deg": [float(v) for v in g], "update": True,
                   "apriori_residual_rms": float(np.sqrt(np.mean(e ** 2)))}
                  for i, g, e in zip(inputs, gamma, r.residuals)]
    params = dict(prior.parameters)
    updates = list(params.get("updates", []))
    updates.append({"points": int(gamma.shape[0]), "forgetting": alpha, "form": form,
                    "prior_sha256": prior.sha256, "prior_method": prior.method})
    params["updates"] = updates
    quality = dict(prior.quality)
    quality["points_used"] = int(quality.get("points_used", 0)) + int(gamma.shape[0])
    quality["effective_points"] = float(r.weight)
    quality["residual_rms_update"] = {lab: float(x) for lab, x in
                                      zip(prior.rows, np.sqrt(np.mean(r.residuals ** 2, 0)))}
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")
    return TMatrix(
        mode=prior.mode, rows=list(prior.rows), columns=list(prior.columns),
        populated=list(prior.populated), T=Tfull, F0=r.F0, std_error=sefull,
        P=r.P[1:, 1:] * 1.0, noise_var=noise_var, P_aug=r.P, sse=r.sse, weight=r.weight,
        units=prior.units, signals=list(prior.signals), harmonics=list(prior.harmonics),
        hub=prior.hub, n_blades=prior.n_blades, operating_point=dict(prior.operating_point),
        method="rls-update", parameters=params,
        inputs=list(prior.inputs) + new_inputs, quality=quality,
        created_utc=now.replace("+00:00", "Z"))


def update_tmatrix(prior, files, *, forgetting: float | None = None,
                   rls_form: str | None = None, defaults: dict | None = None) -> TMatrix:
    """``hhcctl identify --prior``: continue RLS from a T file with new recordings.

    Parameters
    ----------
    prior : str, Path or TMatrix
        The prior T file (its mode, signals, harmonics and rows are kept).
    files : sequence of path
        New recordings, one point each; taken in recording-time order.
    forgetting, rls_form, defaults
        See :func:`update_with_points`.

    Returns
    -------
    TMatrix

    Raises
    ------
    InputError
        Bad files, or recordings whose controls do not match the prior's columns.
    RefusedError
        No steady recording among the new ones, or they mix thrust compensation with
        the prior's operating point.
    """
    tm = prior if isinstance(prior, TMatrix) else TMatrix.read(prior)
    if not files:
        raise InputError("no new recordings given")
    n = len(tm.control_labels)
    points = _load_points(files, tm.mode, tm.signals, tm.harmonics, tm.hub, tm.rows)
    bad = [p for p in points if p.gamma.size != n]
    if bad:
        raise InputError(f"recordings do not have the prior's {n} controls: "
                         + ", ".join(f"{p.file}: {p.gamma.size}" for p in bad))
    used = [p for p in points if p.steady]
    if not used:
        raise RefusedError("no steady recording: " + "; ".join(f"{p.file}: {p.reason}"
                                                              for p in points))
    comp = bool(tm.operating_point.get("thrust_compensation", False))
    mixed = [p.file for p in used if bool(p.controls.get("thrust_compensation", False)) != comp]
    if mixed:
        raise RefusedError(f"thrust compensation differs from the prior's ({'on' if comp else 'off'}"
                           f"): {', '.join(mixed)}; the transfer matrix differs between the two")
    out = update_with_points(
        tm, np.array([p.gamma for p in used]), np.array([p.F for p in used]),
        [{"path": p.file, "sha256": p.sha256, "start_utc": p.start_utc, "steady": True}
         for p in used], forgetting=forgetting, rls_form=rls_form, defaults=defaults)
    out.inputs += [{"path": p.file, "sha256": p.sha256, "start_utc": p.start_utc,
                    "steady": False, "used": False, "gamma_deg": [float(v) for v in p.gamma],
                    "reason": p.reason} for p in points if not p.steady]
    out.quality["excluded"] = list(tm.quality.get("excluded", [])) + [
        {"path": p.file, "reason": p.reason} for p in points if not p.steady]
    out.operating_point["last_start_utc"] = used[-1].start_utc
    return out


@dataclass
class StepUpdate:
    """What the loop's update after one step did to T.

    Attributes
    ----------
    tmatrix : TMatrix
        The updated T.
    correction : dict or None
        ``{"phase_deg", "gain", "residual_ratio"}`` of the phase/gain correction applied,
        None when the step's predicted change was too small against the noise to fit it
        or the fit explained too little of it.
    chi2 : float
        The increment's normalised innovation against the corrected T (about m when it
        describes the rotor).
    inflation : float
        The covariance reset factor of the RLS update (1: none).
    explained : float
        ``|dF - T_new dgamma| / |dF|`` after the update.
    """

    tmatrix: TMatrix
    correction: dict | None
    chi2: float
    inflation: float
    explained: float


def update_on_step(tm: TMatrix, gamma_before, F_before, gamma_after, F_after, *,
                   input_record: dict | None = None, forgetting: float | None = None,
                   correct: bool = True, fit_snr: float = 3.0, detect: float = float("inf"),
                   defaults: dict | None = None) -> StepUpdate:
    """The loop's update of T after a step: phase/gain correction, then Eq. (2).

    1. The step's predicted change ``T dgamma`` (T without its unobservable directions,
       as the controller used it) and the achieved ``dF``: when the prediction stands
       ``fit_snr`` times above the noise of a load difference
       (``sqrt(2 sum sigma_i^2)``), the phase and gain of the response are fitted
       (:func:`hhcctl.pipelines.response_correction.fit_phase_gain`) and, if they explain
       at least half of ``dF``, T's rows are turned and scaled by them.
    2. RLS on the increment (Eq. (2), :func:`hhcctl.pipelines.rls.rls_increment`) with
       forgetting alpha: what the two parameters do not explain.

    F0 becomes ``F_after - T gamma_after`` (the model through the newest point); P is the
    covariance scale of T's rows; ``P_aug`` and ``weight`` are dropped (a later
    ``identify --prior`` rebuilds them from the inputs, which now hold the step).

    Parameters
    ----------
    tm : TMatrix
    gamma_before, F_before, gamma_after, F_after : ndarray
        The step's two points (controls in deg, loads in T's rows).
    input_record : dict, optional
        ``{path, sha256, ...}`` of the step's recording, appended to ``inputs``.
    forgetting : float, optional
        alpha (default ``identification.prior_forgetting``).
    correct : bool
        Fit and apply the phase/gain correction.
    fit_snr : float
    detect : float
        Covariance reset threshold of :func:`rls_increment` (off by default: the
        correction takes that role for this kind of error).
    defaults : dict, optional

    Returns
    -------
    StepUpdate
    """
    from hhcctl.pipelines.response_correction import fit_phase_gain, rotate_rows
    from hhcctl.pipelines.rls import rls_increment

    alpha = _defaults.get(defaults, "identification.prior_forgetting") if forgetting is None \
        else float(forgetting)
    T = tm.active.copy()
    n = T.shape[1]
    P = tm.P if tm.P is not None and np.shape(tm.P) == (n, n) else \
        tm.prior_state()[2][1:, 1:]
    nv = np.asarray(tm.noise_var if tm.noise_var is not None else np.ones(len(tm.rows)), float)
    dg = np.asarray(gamma_after, float) - np.asarray(gamma_before, float)
    dF = np.asarray(F_after, float) - np.asarray(F_before, float)
    pred = tm.observability().truncate(T) @ dg
    sd = float(np.sqrt(2.0 * np.sum(nv)))
    correction = None
    if correct and float(np.linalg.norm(pred)) >= fit_snr * sd:
        pg = fit_phase_gain(tm.rows, pred, dF)
        if pg is not None and pg.residual_ratio < 0.5:
            T = rotate_rows(T, tm.rows, pg.phase_deg, pg.gain)
            correction = {"phase_deg": pg.phase_deg, "gain": pg.gain,
                          "residual_ratio": pg.residual_ratio}
    u = rls_increment(T, P, dg, dF, nv, forgetting=alpha, detect=detect)
    explained = float(np.linalg.norm(dF - u.T @ dg) / max(np.linalg.norm(dF), 1e-300))
    pop = np.asarray(tm.populated, dtype=bool)
    Tfull = np.full_like(tm.T, np.nan)
    Tfull[:, pop] = u.T
    se = np.full_like(tm.T, np.nan)
    se[:, pop] = np.sqrt(np.maximum(np.outer(nv, np.diag(u.P)), 0.0))
    params = dict(tm.parameters)
    params["updates"] = list(params.get("updates", [])) + [{
        "kind": "step", "forgetting": alpha, "correction": correction, "chi2": u.chi2,
        "inflation": u.inflation, "explained": explained, "prior_sha256": tm.sha256}]
    rec = dict(input_record or {})
    rec.update(used=True, steady=rec.get("steady", True), update=True,
               gamma_deg=[float(v) for v in np.asarray(gamma_after, float)],
               apriori_residual_rms=float(np.sqrt(np.mean(u.residual ** 2))))
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")
    new = TMatrix(
        mode=tm.mode, rows=list(tm.rows), columns=list(tm.columns),
        populated=list(tm.populated), T=Tfull,
        F0=np.asarray(F_after, float) - u.T @ np.asarray(gamma_after, float), std_error=se,
        P=u.P, noise_var=nv.copy(), units=tm.units, signals=list(tm.signals),
        harmonics=list(tm.harmonics), hub=tm.hub, n_blades=tm.n_blades,
        operating_point=dict(tm.operating_point), method="rls-update", parameters=params,
        inputs=list(tm.inputs) + [rec], quality=dict(tm.quality),
        created_utc=now.replace("+00:00", "Z"))
    return StepUpdate(tmatrix=new, correction=correction, chi2=u.chi2, inflation=u.inflation,
                      explained=explained)
