"""The controls model: the one place that knows what a control vector is.

conventions.md defines two control vectors gamma (deg):

- tracking: ``[dtheta_01, ..., dtheta_0Nb]``, the collective offset of each blade;
- HHC: ``[theta_2c, theta_2s, theta_3c, theta_3s, theta_4c, theta_4s, theta_5c, theta_5s]``.

Recordings, proposals and the rig exchange controls in the TEDAS header form
(``tedas-like-format.md``)::

    {"theta0_deg": ..., "theta1c_deg": ..., "theta1s_deg": ...,
     "offsets_deg": [...], "hhc_deg": {"2": [c, s], ..., "5": [c, s]},
     "thrust_compensation": bool}

This module converts between the two (:func:`gamma_from_controls`,
:func:`controls_fragment`), names the entries (:func:`control_labels`), checks a header
dict (:func:`validate_controls`), and owns the limit forms of a harmonic's (cos, sin) pair
and the tolerance every limit check uses (:func:`hhc_form`, :class:`ControlLimits`,
:data:`LIMIT_TOL_DEG`). The plant's applied pitch vector (with the collective and its
thrust compensation) is the plant's business: :mod:`hhcctl.hil.controls`.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from hhcctl.errors import InputError

__all__ = [
    "hhc_deg_from_gamma",
    "gamma_or_none",
    "limit_region",
    "describe_limit",
    "MODES",
    "HHC_ORDERS",
    "HHC_KEYS",
    "CONSTRAINTS",
    "LIMIT_TOL_DEG",
    "control_labels",
    "n_controls",
    "gamma_from_controls",
    "controls_fragment",
    "dynamic_list",
    "zero_controls",
    "validate_controls",
    "hhc_form",
    "ControlLimits",
]

#: The two control vectors of conventions.md.
MODES = ("tracking", "hhc")

#: The higher-harmonic orders the META system drives, in gamma order.
HHC_ORDERS = (2, 3, 4, 5)

#: The same orders as the string keys of the header's ``hhc_deg``.
HHC_KEYS = tuple(str(n) for n in HHC_ORDERS)

#: Limit forms of one harmonic's (cos, sin) pair.
CONSTRAINTS = ("l1", "circle", "box")

#: Tolerance of every limit check, deg: a solver's answer on the limit passes, rounding
#: in a JSON round trip does not make it fail.
LIMIT_TOL_DEG = 1e-6

_HEADER_KEYS = ("theta0_deg", "theta1c_deg", "theta1s_deg", "offsets_deg", "hhc_deg",
                "thrust_compensation")


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise InputError(f"mode must be 'tracking' or 'hhc', got {mode!r}")


def n_controls(mode: str, n_blades: int = 4) -> int:
    """Length of gamma: ``n_blades`` in tracking (the META rotor has 4), 8 in HHC."""
    _check_mode(mode)
    if mode == "hhc":
        return 2 * len(HHC_ORDERS)
    if n_blades is None or int(n_blades) < 1:
        raise InputError("tracking needs the number of blades")
    return int(n_blades)


def control_labels(mode: str, n_blades: int = 4) -> list[str]:
    """The names of gamma's entries, in order.

    Returns
    -------
    list of str
        ``dtheta_01 .. dtheta_0Nb`` (tracking) or ``theta_2c, theta_2s, .., theta_5s``.
    """
    _check_mode(mode)
    if mode == "tracking":
        return [f"dtheta_0{b}" for b in range(1, n_controls(mode, n_blades) + 1)]
    return [f"theta_{n}{cs}" for n in HHC_ORDERS for cs in "cs"]


def gamma_from_controls(controls: dict, mode: str, path: str | None = None,
                        n_blades: int | None = None) -> np.ndarray:
    """The control vector gamma (deg, conventions order) from a header ``controls`` dict.

    Parameters
    ----------
    controls : dict
        Header form; HHC orders left out are zero.
    mode : {"tracking", "hhc"}
    path : str, optional
        Named in the error.
    n_blades : int, optional
        In tracking, the number of offsets required.

    Raises
    ------
    InputError
        The entry the mode needs is missing, malformed or not finite.
    """
    _check_mode(mode)
    if not isinstance(controls, dict):
        raise InputError("header has no controls", path)
    try:
        if mode == "tracking":
            g = np.asarray(controls["offsets_deg"], dtype=float)
            if g.ndim != 1 or g.size == 0 or (n_blades is not None and g.size != n_blades):
                raise ValueError
        else:
            hhc = controls["hhc_deg"]
            g = np.asarray([hhc.get(k, [0.0, 0.0]) for k in HHC_KEYS], dtype=float).reshape(8)
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError):
        key = "offsets_deg" if mode == "tracking" else "hhc_deg"
        raise InputError(f"controls.{key} is missing or malformed", path) from None
    if not np.all(np.isfinite(g)):
        raise InputError("controls hold non-finite values", path)
    return g


def controls_fragment(mode: str, gamma, thrust_compensation: bool = False) -> dict:
    """The header-``controls`` fragment that applies ``gamma`` (conventions order).

    Returns
    -------
    dict
        ``{"offsets_deg": [...]}`` in tracking mode or ``{"hhc_deg": {"2": [c, s], ...}}``
        in HHC mode, plus ``thrust_compensation``.
    """
    _check_mode(mode)
    g = [round(float(v), 12) for v in np.asarray(gamma, dtype=float)]
    if mode == "tracking":
        frag = {"offsets_deg": g}
    else:
        frag = {"hhc_deg": hhc_deg_from_gamma(g)}
    frag["thrust_compensation"] = bool(thrust_compensation)
    return frag


def hhc_deg_from_gamma(gamma) -> dict:
    """The header's ``hhc_deg`` (``{"2": [c, s], ..., "5": [c, s]}``) from HHC gamma, deg.

    The values are kept as given (no rounding): the rig stores the commanded floats.

    Raises
    ------
    InputError
        ``gamma`` does not hold two values per HHC order.
    """
    g = list(gamma)
    if len(g) != 2 * len(HHC_ORDERS):
        raise InputError(f"HHC gamma has {len(g)} values, expected {2 * len(HHC_ORDERS)}")
    return {k: [g[2 * i], g[2 * i + 1]] for i, k in enumerate(HHC_KEYS)}


def gamma_or_none(controls, mode: str) -> list[float] | None:
    """Header ``controls`` as gamma (floats, deg), or None where they hold none for the mode.

    For what shows or compares a rig's or a recording's controls and can do without them
    (a report, a rig status, a replayed journal); a reader that needs them calls
    `gamma_from_controls`, which says what is wrong.
    """
    try:
        return [float(v) for v in gamma_from_controls(controls or {}, mode)]
    except InputError:
        return None


def dynamic_list(controls: dict) -> list[float]:
    """Every dynamic input of a (validated) header dict: offsets, then 2c, 2s .. 5s, deg.

    Plain Python on a dozen numbers: the rig's set-controls path calls it, where numpy's
    per-call overhead would be most of the cost.
    """
    hhc = controls.get("hhc_deg", {})
    return ([float(v) for v in controls["offsets_deg"]]
            + [float(v) for k in HHC_KEYS for v in hhc.get(k, (0.0, 0.0))])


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
            "hhc_deg": {k: [0.0, 0.0] for k in HHC_KEYS},
            "thrust_compensation": False}


def _finite(value, what: str) -> float:
    if isinstance(value, bool):
        raise InputError(f"controls: {what} must be a number, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"controls: {what} must be a number, got {value!r:.40}") from None
    if not math.isfinite(x):
        raise InputError(f"controls: {what} must be finite, got {value!r:.40}")
    return x


def validate_controls(controls: dict, n_blades: int) -> dict:
    """Check a header controls dict and return a normalised deep copy.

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
    unknown = sorted(set(controls) - set(_HEADER_KEYS))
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
    norm = {k: [0.0, 0.0] for k in HHC_KEYS}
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


def hhc_form(c: float, s: float, constraint: str) -> float:
    """The limited quantity of one harmonic's ``(cos, sin)`` pair, deg.

    ``"l1"``: ``|c| + |s|`` (the source paper's linear form); ``"circle"``:
    ``sqrt(c^2 + s^2)``; ``"box"``: ``max(|c|, |s|)``.
    """
    if constraint == "l1":
        return abs(c) + abs(s)
    if constraint == "circle":
        return math.hypot(c, s)
    return max(abs(c), abs(s))


def limit_region(mode: str, constraint: str) -> str:
    """The one name of the region a limit allows, as every output prints it.

    In tracking mode each control is one blade's offset, so every controller form
    (``l1``, ``circle``, ``box`` per control) is the same region, each blade within
    +-delta: its name is ``box``, the name ``excite`` uses. In HHC mode the form of each
    harmonic's (cos, sin) pair (:func:`hhc_form`) is the name.
    """
    return "box" if mode == "tracking" else str(constraint)


def describe_limit(mode: str, constraint: str, delta_deg) -> str:
    """A limit in words: ``0.3 deg, box (each blade offset within +-0.3 deg)``."""
    d = f"{float(delta_deg):g}" if isinstance(delta_deg, (int, float)) else "delta"
    region = limit_region(mode, constraint)
    what = {"box": (f"each blade offset within +-{d} deg" if mode == "tracking"
                    else f"|cos|, |sin| of each harmonic within {d} deg"),
            "l1": f"|cos| + |sin| of each harmonic within {d} deg",
            "circle": f"amplitude of each harmonic within {d} deg"}.get(region, region)
    return f"{d} deg, {region} ({what})"


@dataclass(frozen=True)
class ControlLimits:
    """Limits a control vector must respect: the solver's, a proposal's or the rig's.

    Attributes
    ----------
    tracking_max_offset_deg : float or None
        Largest |offset| of any blade, deg (None: no limit).
    hhc_max_deg : float or None
        Largest :func:`hhc_form` of any harmonic, deg (None: no limit).
    constraint : {"l1", "circle", "box"}
        The HHC limit form.
    max_step_deg : float or None
        Largest change of one entry from the controls it replaces, deg (None or 0: none).
    """

    tracking_max_offset_deg: float | None = None
    hhc_max_deg: float | None = None
    constraint: str = "l1"
    max_step_deg: float | None = None

    @classmethod
    def from_rig(cls, limits: dict) -> "ControlLimits":
        """From the ``limits`` of a rig's state report (``rig status``)."""
        step = limits.get("max_step_deg")
        return cls(limits.get("tracking_max_offset_deg"), limits.get("hhc_max_deg"),
                   limits.get("hhc_constraint", "l1"), step if step else None)

    @classmethod
    def uniform(cls, delta_deg: float, constraint: str = "l1",
                max_step_deg: float | None = None) -> "ControlLimits":
        """One delta for both modes, as the controller and a proposal state it."""
        return cls(delta_deg, delta_deg, constraint, max_step_deg)

    def violation(self, mode: str, gamma, previous=None) -> str | None:
        """The first limit ``gamma`` breaks, as a phrase, or None when it keeps them all.

        Parameters
        ----------
        mode : {"tracking", "hhc"}
        gamma : sequence of float
            The controls, deg.
        previous : sequence of float, optional
            The controls ``gamma`` replaces (for the step limit), deg.
        """
        g = [float(v) for v in gamma]
        if mode == "tracking":
            m = self.tracking_max_offset_deg
            for b, v in enumerate(g, 1):
                if m is not None and abs(v) > m + LIMIT_TOL_DEG:
                    return f"offset of blade {b} is {v:+.4f} deg, beyond the limit {m:g} deg"
        else:
            m = self.hhc_max_deg
            for i, k in enumerate(HHC_KEYS):
                value = hhc_form(g[2 * i], g[2 * i + 1], self.constraint)
                if m is not None and value > m + LIMIT_TOL_DEG:
                    return (f"{k}/rev HHC {self.constraint} amplitude {value:.4f} deg, beyond the "
                            f"limit {m:g} deg")
        step = self.max_step_deg
        if step and previous is not None and len(previous) == len(g):
            worst = max(abs(a - float(b)) for a, b in zip(g, previous))
            if worst > step + LIMIT_TOL_DEG:
                return f"step of {worst:.4f} deg exceeds the max step {step:g} deg"
        return None
