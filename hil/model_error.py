"""Model error on demand: the plant's response to the controls, rotated and scaled.

``rig serve --response-phase-deg PHASE --response-gain GAIN`` and ``simulate`` (and the
demo's ``--model-error PHASE,GAIN``) make the rotor answer the controls differently from
the T that was identified on it, the case the loop's update and divergence guard exist
for (docs/loop.md). Every control-induced change of a hub harmonic, relative to the
response at the trim controls, is rotated by PHASE and scaled by GAIN:

    hub'(u) = hub(u_trim) + GAIN * R_n(PHASE) (hub(u) - hub(u_trim))

where ``R_n`` turns each harmonic's ``(c, s)`` pair by +PHASE in the c-s plane (complex
amplitude ``c - i s`` times ``exp(-i PHASE)``: the response lags by PHASE in ``n psi``);
the means (n = 0) are only scaled. The balance transducers read the perturbed hub loads,
so every channel, the hub loads and the true T (:meth:`ModelError.apply_to_jacobian`)
see the same error; the baseline (trim) loads do not change. The pitch channels are what
the actuators apply and are left alone.

This is a layer over the steady model (:class:`PerturbedModel`), attached at one point
of :class:`hhcctl.hil.plant.RotorPlant`, so that it does not depend on how the rotor and
balance physics compute ``hub(u)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hhcctl.errors import InputError
from hhcctl.pipelines.response_correction import rotate_rows

__all__ = ["ModelError", "PerturbedModel", "parse_model_error"]


@dataclass(frozen=True)
class ModelError:
    """A rotation and scaling of the response to the controls.

    Attributes
    ----------
    phase_deg : float
        Rotation of every harmonic's (c, s) change, deg.
    gain : float
        Scale of every change (> 0).
    """

    phase_deg: float = 0.0
    gain: float = 1.0

    def __post_init__(self):
        if not (math.isfinite(self.phase_deg) and math.isfinite(self.gain) and self.gain > 0):
            raise InputError(f"model error needs a finite phase and a positive gain, got "
                             f"phase {self.phase_deg} deg, gain {self.gain}")

    @property
    def active(self) -> bool:
        """False for the identity (no rotation, unit gain)."""
        return self.phase_deg != 0.0 or self.gain != 1.0

    def _rotation(self):
        a = math.radians(self.phase_deg)
        return self.gain * math.cos(a), self.gain * math.sin(a)

    def apply(self, delta: np.ndarray) -> np.ndarray:
        """Rotate and scale harmonic changes along the last axis ``(2K+1)``.

        Parameters
        ----------
        delta : ndarray, shape (..., 2K+1)
            Mean, then (c, s) of n = 1..K.

        Returns
        -------
        ndarray, same shape
        """
        d = np.asarray(delta, dtype=float)
        gc, gs = self._rotation()
        out = np.empty_like(d)
        out[..., 0] = self.gain * d[..., 0]
        c, s = d[..., 1::2], d[..., 2::2]
        out[..., 1::2] = gc * c - gs * s
        out[..., 2::2] = gs * c + gc * s
        return out

    def apply_to_jacobian(self, J: np.ndarray, outputs) -> np.ndarray:
        """The perturbed plant's true T from the unperturbed one's.

        Parameters
        ----------
        J : ndarray, shape (len(outputs), n)
            From :func:`hhcctl.hil.plant.jacobian`.
        outputs : sequence of str
            Its row labels (``"Z1.1c"``, ``"Fz.0"``); each harmonic's c and s rows must
            both be present (the rotation is
            :func:`hhcctl.pipelines.response_correction.rotate_rows`).

        Returns
        -------
        ndarray, same shape
        """
        return rotate_rows(J, list(outputs), self.phase_deg, self.gain)


def parse_model_error(text: str) -> ModelError:
    """``"PHASE,GAIN"`` (deg, factor), e.g. ``"95,1"`` -> :class:`ModelError`.

    Raises
    ------
    InputError
        Not two numbers, or a gain that is not positive.
    """
    try:
        phase, gain = (float(v) for v in str(text).split(","))
    except ValueError:
        raise InputError(f"model error must be PHASE,GAIN (deg, factor), got {text!r}") from None
    return ModelError(phase, gain)


class PerturbedModel:
    """A steady model whose hub response to the controls carries a :class:`ModelError`.

    Everything but ``steady``, ``steady_signals`` and ``derivatives`` is the wrapped
    model's own.

    Parameters
    ----------
    model : SteadyModel
        The unperturbed model (``steady(u) -> (hub, lambda0)``, ``signals(hub, pitch)``,
        ``pitch(u)``, ``derivatives(u, directions)``).
    error : ModelError
    u_ref : ndarray
        The applied vector at trim, the reference of the changes.
    """

    def __init__(self, model, error: ModelError, u_ref: np.ndarray):
        self._inner = model
        self.error = error
        self._ref = np.array(model.steady(np.asarray(u_ref, dtype=float))[0], dtype=float)

    def __getattr__(self, name):
        # only reached for names this class lacks; "_inner" itself is missing while an
        # instance is unpickled in the plant's child process
        if name == "_inner" or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self._inner, name)

    def steady(self, u, tol: float | None = None, path=None):
        """Hub harmonics (6, 2K+1) and lambda_0 at applied vector u, perturbed (``tol``,
        ``path``: :meth:`hhcctl.hil.steady.SteadyModel.steady`)."""
        hub, lam0 = self._inner.steady(u, tol, path)
        return self._ref + self.error.apply(hub - self._ref), lam0

    def steady_signals(self, u) -> np.ndarray:
        """All signals' harmonics (n_signals, 2K+1) with the perturbed hub loads."""
        hub, _ = self.steady(u)
        return self._inner.signals(hub, self._inner.pitch(u))

    def derivatives(self, u, directions: np.ndarray) -> np.ndarray:
        """Exact derivatives (n_signals, 2K+1, k); the pitch channels are not perturbed."""
        d = np.asarray(self._inner.derivatives(u, directions), dtype=float)
        out = self.error.apply(np.moveaxis(d, 2, 1))           # (signals, k, 2K+1)
        out = np.moveaxis(out, 1, 2)
        n_tr = self._inner.balance.reading_matrix.shape[0]
        n_p = np.asarray(self._inner.pitch(np.asarray(u, dtype=float))).shape[0]
        out[n_tr:n_tr + n_p] = d[n_tr:n_tr + n_p]
        return out
