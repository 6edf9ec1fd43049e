"""Blade-pitch controls: the TEDAS header ``controls`` dict and the applied pitch vector.

The header form (``../shared/specs/tedas-like-format.md``) is what operators, recordings
and the rig exchange. The plant works on the *applied* vector ``u`` (degrees)::

    u = [theta_0, theta_1c, theta_1s, dtheta_01 .. dtheta_0Nb,
         theta_2c, theta_2s, theta_3c, theta_3s, theta_4c, theta_4s, theta_5c, theta_5s]

where ``theta_0`` already holds the feed-forward thrust compensation of conventions.md
(``theta_0 - mean(offsets)`` when it is on). The HHC part of ``u`` and the gamma vector of
conventions.md share one order.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from hhcctl.errors import InputError

__all__ = [
    "HHC_ORDERS",
    "zero_controls",
    "validate_controls",
    "applied_vector",
    "gamma_map",
    "n_applied",
]

#: The higher-harmonic orders the META system drives, in gamma order.
HHC_ORDERS = (2, 3, 4, 5)

_KEYS = ("theta0_deg", "theta1c_deg", "theta1s_deg", "offsets_deg", "hhc_deg",
         "thrust_compensation")


def n_applied(n_blades: int) -> int:
    """Length of the applied pitch vector ``u`` for ``n_blades`` blades."""
    return 3 + n_blades + 2 * len(HHC_ORDERS)


def zero_controls(n_blades: int, theta0_deg: float = 0.0, theta1c_deg: float = 0.0,
                  theta1s_deg: float = 0.0) -> dict:
    """Controls dict with the given primary controls and no offsets or HHC.

    Parameters
    ----------
    n_blades : int
        Number of blades.
    theta0_deg, theta1c_deg, theta1s_deg : float
        Collective (at 0.75 R) and cyclic pitch, deg.
    """
    return {"theta0_deg": float(theta0_deg), "theta1c_deg": float(theta1c_deg),
            "theta1s_deg": float(theta1s_deg), "offsets_deg": [0.0] * n_blades,
            "hhc_deg": {str(n): [0.0, 0.0] for n in HHC_ORDERS},
            "thrust_compensation": False}


def _finite(value, what: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"controls: {what} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise InputError(f"controls: {what} must be finite, got {value!r}")
    return x


def validate_controls(controls: dict, n_blades: int) -> dict:
    """Check a controls dict and return a normalised deep copy.

    Missing keys are not allowed; ``hhc_deg`` may leave out orders (they are zero).

    Parameters
    ----------
    controls : dict
        Header form, see the module docstring.
    n_blades : int
        Number of blades the offsets must cover.

    Returns
    -------
    dict
        A copy with floats, a list of ``n_blades`` offsets and every HHC order present.

    Raises
    ------
    InputError
        Naming the first fault.
    """
    if not isinstance(controls, dict):
        raise InputError(f"controls must be a dict, got {type(controls).__name__}")
    unknown = sorted(set(controls) - set(_KEYS))
    if unknown:
        raise InputError(f"controls: unknown key {unknown[0]!r}")
    out = {}
    for key in ("theta0_deg", "theta1c_deg", "theta1s_deg"):
        if key not in controls:
            raise InputError(f"controls: {key} missing")
        out[key] = _finite(controls[key], key)
    offsets = controls.get("offsets_deg", [0.0] * n_blades)
    if not isinstance(offsets, (list, tuple, np.ndarray)) or len(offsets) != n_blades:
        raise InputError(f"controls: offsets_deg must list {n_blades} blade offsets")
    out["offsets_deg"] = [_finite(x, "offsets_deg") for x in offsets]
    hhc = controls.get("hhc_deg", {})
    if not isinstance(hhc, dict):
        raise InputError("controls: hhc_deg must map orders '2'..'5' to [cos, sin]")
    norm = {str(n): [0.0, 0.0] for n in HHC_ORDERS}
    for key, pair in hhc.items():
        if str(key) not in norm:
            raise InputError(f"controls: hhc_deg order {key!r} is not one of 2..5")
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            raise InputError(f"controls: hhc_deg[{key!r}] must be [cos, sin]")
        norm[str(key)] = [_finite(pair[0], f"hhc_deg[{key}]"), _finite(pair[1], f"hhc_deg[{key}]")]
    out["hhc_deg"] = norm
    tc = controls.get("thrust_compensation", False)
    if not isinstance(tc, (bool, np.bool_)):
        raise InputError("controls: thrust_compensation must be true or false")
    out["thrust_compensation"] = bool(tc)
    return copy.deepcopy(out)


def applied_vector(controls: dict, n_blades: int) -> np.ndarray:
    """The applied pitch vector ``u`` (deg) of a (validated) controls dict.

    Thrust compensation lowers the applied collective by the mean offset
    (conventions.md); the offsets themselves are applied unchanged.
    """
    c = validate_controls(controls, n_blades)
    off = np.asarray(c["offsets_deg"], dtype=float)
    theta0 = c["theta0_deg"] - (off.mean() if c["thrust_compensation"] else 0.0)
    hhc = [v for n in HHC_ORDERS for v in c["hhc_deg"][str(n)]]
    return np.concatenate([[theta0, c["theta1c_deg"], c["theta1s_deg"]], off, hhc])


def gamma_map(n_blades: int, mode: str, thrust_compensation: bool) -> np.ndarray:
    """Matrix ``M`` with ``du = M @ dgamma``: how a gamma change moves the applied vector.

    Parameters
    ----------
    n_blades : int
        Number of blades.
    mode : {"tracking", "hhc"}
        Which gamma of conventions.md.
    thrust_compensation : bool
        Whether offsets also lower the collective by their mean.

    Returns
    -------
    ndarray, shape (n_applied, len(gamma))
    """
    n_u = n_applied(n_blades)
    if mode == "tracking":
        m = np.zeros((n_u, n_blades))
        m[3:3 + n_blades, :] = np.eye(n_blades)
        if thrust_compensation:
            m[0, :] = -1.0 / n_blades
    elif mode == "hhc":
        k = 2 * len(HHC_ORDERS)
        m = np.zeros((n_u, k))
        m[3 + n_blades:, :] = np.eye(k)
    else:
        raise InputError(f"mode must be 'tracking' or 'hhc', got {mode!r}")
    return m
