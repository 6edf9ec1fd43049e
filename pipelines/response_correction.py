"""Phase and gain of the rotor's response against T: the two-parameter correction.

A rotor whose response drifts (hall recirculation, thrust, temperature, another day)
answers the controls with roughly the same pattern, turned in phase and scaled in gain:
each harmonic's complex amplitude ``z = c + i s`` of the change is multiplied by
``g exp(i phi)``. That error is two numbers, so one controller step measures it — where
RLS (Eq. (2)) learns only the column of T along the step and needs as many independent
steps as T has observable directions.

:func:`fit_phase_gain` estimates ``g exp(i phi)`` from a step's predicted and achieved
load changes (complex least squares over the (c, s) pairs, mean rows left out);
:func:`rotate_rows` applies it to T (or to any row-labelled vector). The loop applies the
fitted correction to T after each step and then the RLS update of the same step
(docs/loop.md), which learns whatever part of the error is not of this form.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hhcctl.labels import harmonic_pairs

__all__ = ["PhaseGain", "fit_phase_gain", "rotate_rows", "harmonic_pairs"]

def rotate_rows(X: np.ndarray, rows, phase_deg: float, gain: float) -> np.ndarray:
    """Turn every (c, s) pair along axis 0 by ``phase_deg`` and scale by ``gain``.

    ``(c, s) -> g (c cos phi - s sin phi, c sin phi + s cos phi)``, i.e. ``z -> g e^{i phi} z``
    with ``z = c + i s``; mean rows are scaled only.

    Parameters
    ----------
    X : ndarray, shape (m,) or (m, n)
    rows : list of str
    phase_deg, gain : float

    Returns
    -------
    ndarray, same shape
    """
    X = np.asarray(X, dtype=float)
    pairs, means = harmonic_pairs(rows)
    a = math.radians(phase_deg)
    gc, gs = gain * math.cos(a), gain * math.sin(a)
    out = X.copy()
    for i, j in pairs:
        out[i] = gc * X[i] - gs * X[j]
        out[j] = gs * X[i] + gc * X[j]
    for i in means:
        out[i] = gain * X[i]
    return out


@dataclass
class PhaseGain:
    """A fitted response correction.

    Attributes
    ----------
    phase_deg, gain : float
        ``achieved ~ gain * R(phase) * predicted``.
    residual_ratio : float
        ``|achieved - fit| / |achieved|``: how much of the achieved change the two
        parameters leave unexplained.
    """

    phase_deg: float
    gain: float
    residual_ratio: float


def fit_phase_gain(rows, predicted: np.ndarray, achieved: np.ndarray) -> PhaseGain | None:
    """Least-squares ``g e^{i phi}`` with ``achieved ~ g e^{i phi} predicted`` per harmonic.

    Parameters
    ----------
    rows : list of str
    predicted, achieved : ndarray (m,)
        Predicted and measured load changes of one step (``T dgamma`` and ``dF``).

    Returns
    -------
    PhaseGain or None
        None when the predicted change has no harmonic content.
    """
    p = np.asarray(predicted, dtype=float)
    a = np.asarray(achieved, dtype=float)
    pairs, _ = harmonic_pairs(rows)
    if not pairs:
        return None
    i, j = np.array(pairs).T
    zp = p[i] + 1j * p[j]
    za = a[i] + 1j * a[j]
    den = float(np.sum(np.abs(zp) ** 2))
    if not den > 0:
        return None
    c = complex(np.sum(np.conj(zp) * za)) / den
    fit = c * zp
    res = float(np.sqrt(np.sum(np.abs(za - fit) ** 2) / max(np.sum(np.abs(za) ** 2), 1e-300)))
    return PhaseGain(phase_deg=math.degrees(math.atan2(c.imag, c.real)), gain=abs(c),
                     residual_ratio=res)
