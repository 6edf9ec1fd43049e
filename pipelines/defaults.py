"""Controller and identification defaults, in one place.

Every tunable number of the identification (:mod:`hhcctl.pipelines.identification`)
and the controller (:mod:`hhcctl.pipelines.controller`) has its default here, keyed
``'<module>.<param>'``. A TOML file overrides any of them::

    [controller]
    w_gamma = 1e-4
    solver = "daqp"

    [identification]
    forgetting = 0.98

:func:`load_defaults` returns a plain dict (a fresh copy; nothing is global state).
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

from hhcctl.input_files import is_finite_number, load_toml
from hhcctl.errors import InputError

__all__ = ["DEFAULTS", "RANGES", "load_defaults", "check_setting", "get"]

#: The documented defaults (docs/controller.md, docs/tmatrix.md).
DEFAULTS: dict[str, object] = {
    # -- identification -----------------------------------------------------------
    "identification.method": "batch",          # "rls" | "batch"
    "identification.forgetting": 1.0,          # RLS exponential window alpha, 0 < alpha <= 1
    "identification.p0": 1.0e6,                # RLS initial covariance P0 = p0 * I (deg^-2)
    "identification.rls_form": "textbook",     # "textbook" | "printed" (Eq. (2) as printed)
    "identification.weighted": False,          # batch: weight by measured coefficient variance
    "identification.columns": 8,               # fixed T width (the paper's 8x8); 0 = no padding
    "identification.outlier_threshold": 4.0,   # standardised residual of a move-line outlier
    "identification.drop_outliers": False,
    "identification.rank_tol": 1.0e-6,         # smallest/largest singular value of the excitation
    # RLS continued from a prior T (identify --prior, the loop's update after every step):
    # each older point weighs alpha times the next one, so the prior's points fade as the
    # rotor's response drifts away from them (docs/tmatrix.md, "Updating T")
    "identification.prior_forgetting": 0.8,
    # the update's P stays within this many times the identification's trace(P) (bounded
    # trace: forgetting with uninformative steps cannot erode T's rank), and is reset up
    # to it when an increment's chi-square per row exceeds update_reset
    "identification.update_trace_ratio": 10.0,
    "identification.update_reset": 4.0,
    # -- controller ---------------------------------------------------------------
    # Weights are relative: W_F = w_F * I (per row, 1/unit^2), and W_gamma, W_dgamma are
    # w_gamma * s * I and w_dgamma * s * I with s = trace(T^T W_F T) / n, so the defaults
    # keep their meaning whatever the size of T's entries.
    "controller.w_F": 1.0,
    "controller.w_gamma": 1.0e-4,
    "controller.w_dgamma": 1.0e-4,
    "controller.weights_relative": True,
    "controller.constraint": "l1",             # "l1" | "circle" | "box"
    "controller.form": "four",                 # l1 form: "four" (4 inequalities) | "xpm" (paper's x+/x-)
    "controller.thrust": "hold",               # tracking: "hold" | "free"
    "controller.thrust_compensation": False,
    "controller.max_step": None,               # deg, |gamma_{k+1} - gamma_k| <= max_step
    "controller.min_adjust": 0.0,              # L1 penalty on the change (N^2/deg scale, relative)
    "controller.cautious": True,               # the step pays T's own uncertainty: dgamma^T (sum_i w_i sigma_i^2) P dgamma
    "controller.rank_snr": 3.0,                # rank rule: keep directions of T with gain >= this x their noise; 0 = off
    "controller.solver": "clarabel",
    "controller.limit_tol": 1.0e-9,            # deg: limits must hold to this in verification
    "controller.kkt_tol": 1.0e-6,              # relative KKT residual accepted by verification
}


#: Sane ranges of the numeric settings, ``name: (low, high, low_open)``: a value must be
#: finite and in ``[low, high]`` (``(low, high]`` when ``low_open``). Checked for a TOML
#: file and for values given on the command line alike (:func:`check_setting`).
RANGES: dict[str, tuple[float, float, bool]] = {
    "identification.forgetting": (0.0, 1.0, True),
    "identification.p0": (0.0, 1e12, True),
    "identification.columns": (0, 64, False),
    "identification.outlier_threshold": (0.0, 1e6, True),
    "identification.rank_tol": (0.0, 1.0, True),
    "identification.prior_forgetting": (0.0, 1.0, True),
    "identification.update_trace_ratio": (1.0, 1e6, False),
    "identification.update_reset": (0.0, 1e12, True),
    "controller.rank_snr": (0.0, 1e3, False),
    "controller.w_F": (0.0, 1e12, False),
    "controller.w_gamma": (0.0, 1e12, False),
    "controller.w_dgamma": (0.0, 1e12, False),
    "controller.max_step": (0.0, 10.0, True),
    "controller.min_adjust": (0.0, 1e12, False),
    "controller.limit_tol": (0.0, 1.0, True),
    "controller.kkt_tol": (0.0, 1.0, True),
}


def check_setting(name: str, value, path=None):
    """Return ``value`` if it is within :data:`RANGES` for ``name``; else InputError.

    ``None`` (not set) and settings without a range pass unchanged.
    """
    if value is None or name not in RANGES:
        return value
    lo, hi, lo_open = RANGES[name]
    values = value if isinstance(value, list) and name in _PER_ROW else [value]
    for v in values:
        if not is_finite_number(v, lo, hi) or (lo_open and v == lo) or (
                isinstance(DEFAULTS[name], int) and not isinstance(v, int)):
            side = "(" if lo_open else "["
            raise InputError(f"{name.split('.', 1)[1]} must be a finite number in {side}{lo:g}, {hi:g}], "
                             f"got {v!r}", path)
    return value


#: Settings that also take one value per row or per control (a diagonal weight matrix).
_PER_ROW = {"controller.w_F", "controller.w_gamma", "controller.w_dgamma"}


def load_defaults(path: str | Path | None = None) -> dict[str, object]:
    """Return the defaults, overridden by a TOML file if given.

    Parameters
    ----------
    path : str or Path, optional
        TOML file with ``[controller]`` and/or ``[identification]`` tables whose keys are
        the parameter names of :data:`DEFAULTS`.

    Returns
    -------
    dict
        ``'module.param' -> value``.

    Raises
    ------
    InputError
        The file is not TOML, or names a key that does not exist, or a value of the wrong
        type.
    """
    values = copy.deepcopy(DEFAULTS)
    if path is None:
        return values
    doc = load_toml(path, what="defaults file")
    for section, table in doc.items():
        if not isinstance(table, dict):
            raise InputError(f"top-level key {section!r} must be a table", path)
        for key, value in table.items():
            name = f"{section}.{key}"
            if name not in values:
                raise InputError(f"unknown setting {name!r}", path)
            old = DEFAULTS[name]
            if name in _PER_ROW and isinstance(value, list):
                # A weight per row (W_F) or per control (W_gamma, W_dgamma): a diagonal.
                if not value or len(value) > 4096 or not all(is_finite_number(v, 0.0, 1e12) for v in value):
                    raise InputError(f"{name} must be a number or a list of numbers in [0, 1e12]", path)
                values[name] = [float(v) for v in value]
                continue
            if old is not None and not isinstance(value, type(old)) and not (
                    isinstance(old, float) and isinstance(value, int)
                    and not isinstance(value, bool)):
                raise InputError(f"{name} must be {type(old).__name__}, got {value!r}", path)
            if isinstance(value, float) and not math.isfinite(value):
                raise InputError(f"{name} must be finite", path)
            check_setting(name, value, path)
            values[name] = float(value) if isinstance(old, float) else value
    return values


def get(values: dict[str, object] | None, name: str):
    """Look one setting up in ``values`` (or the built-in defaults)."""
    return (DEFAULTS if values is None else values)[name]
