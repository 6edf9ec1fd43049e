"""The rotor balance: transducer geometry, load split, gain mismatch and calibration.

The balance is a rigid plate in the plane ``z = 0``; the hub centre, where the hub loads
of conventions.md are referred, is ``hub_height_m`` above it. Transducer i stands at
``(r cos a, r sin a, 0)`` and measures the force along its direction ``d`` (``Z``: +z,
``X``: +x, ``Y``: +y). Equilibrium of the plate, ``E f = [F; M_bal]`` with columns
``[d_i; p_i x d_i]``, is solved with the minimum-norm split ``f = E^+ w`` (equal
transducer stiffness; the four Z transducers are one more than statics needs). A reading
is ``(1 + g_i)`` times the transducer's force (per-transducer gain mismatch). The
calibration matrix written into every header is the exact inverse of that chain, as a
load calibration of the real balance would find it: ``loads = C @ readings``.

The stand carrying the balance may have structural modes (scenario parameters): a
vertical mode (``vertical_mode_hz``, ``vertical_damping``), excited by Fz, and a rocking
mode (``rocking_mode_hz``, ``rocking_damping``), excited by the in-plane forces at the hub
height and the hub moments (Fx, Fy, Mx, My); the torque Mz and any mode left unset take
the common ``mode_hz`` / ``mode_damping``. The loads the balance feels at n/rev are the hub
loads times their mode's base-excitation amplification, and a static calibration passes
them on as they are (:meth:`Balance.dynamic`). The axisymmetric stand's two rocking
directions share one frequency (no cross-coupling between the modes is modelled).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hhcctl.errors import InputError

__all__ = ["Transducer", "Balance"]

_DIRECTIONS = {"Z": (0.0, 0.0, 1.0), "X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0)}


@dataclass(frozen=True)
class Transducer:
    """One balance transducer.

    Attributes
    ----------
    name : str
        Channel name (``Z1`` ...).
    axis : {"Z", "X", "Y"}
        Direction of the force it measures.
    azimuth_deg : float
        Position azimuth, measured like psi from x toward y, deg.
    radius_m : float
        Position radius, m.
    gain_error : float
        Relative gain mismatch g (reading = (1 + g) * force).
    """

    name: str
    axis: str
    azimuth_deg: float
    radius_m: float
    gain_error: float = 0.0


class Balance:
    """Load-to-reading map and calibration of a six-component balance.

    Parameters
    ----------
    transducers : sequence of Transducer
    hub_height_m : float
        Height of the hub centre above the balance plane, m.
    """

    def __init__(self, transducers, hub_height_m: float, mode_hz: float = 0.0,
                 mode_damping: float = 0.05, vertical_mode_hz: float | None = None,
                 vertical_damping: float | None = None, rocking_mode_hz: float | None = None,
                 rocking_damping: float | None = None):
        def pick(v, default):
            return float(default if v is None else v)

        vertical = (pick(vertical_mode_hz, mode_hz), pick(vertical_damping, mode_damping))
        rocking = (pick(rocking_mode_hz, mode_hz), pick(rocking_damping, mode_damping))
        common = (float(mode_hz), float(mode_damping))
        for what, (hz, zeta) in (("mode", common), ("vertical mode", vertical),
                                 ("rocking mode", rocking)):
            if not (hz >= 0 and 0 < zeta < 1):
                raise InputError(f"balance: stand {what} frequency {hz} Hz must be >= 0 and "
                                 f"its damping {zeta} in (0, 1)")
        self.mode_hz, self.mode_damping = common
        #: (frequency Hz, damping ratio) of the stand mode each hub load excites, LOADS order
        self.load_modes = (rocking, rocking, vertical, rocking, rocking, common)
        self.transducers = tuple(transducers)
        self.hub_height_m = float(hub_height_m)
        cols = []
        for t in self.transducers:
            if t.axis not in _DIRECTIONS:
                raise InputError(f"balance: transducer {t.name} axis {t.axis!r} is not Z, X or Y")
            d = np.array(_DIRECTIONS[t.axis])
            a = math.radians(t.azimuth_deg)
            p = t.radius_m * np.array([math.cos(a), math.sin(a), 0.0])
            cols.append(np.concatenate([d, np.cross(p, d)]))
        e = np.array(cols).T                                  # (6, n)
        if np.linalg.matrix_rank(e) < 6:
            raise InputError("balance: the transducers cannot resolve all six hub loads")
        h = self.hub_height_m
        # Hub-centre loads -> balance-plane loads: M_bal = M_hub + (0, 0, h) x F.
        shift = np.eye(6)
        shift[3, 1] = -h
        shift[4, 0] = h
        gains = np.array([1.0 + t.gain_error for t in self.transducers])
        #: readings = R @ hub_loads  (n x 6)
        self.reading_matrix = gains[:, None] * (np.linalg.pinv(e) @ shift)
        #: hub_loads = C @ readings  (6 x n), the header's calibration
        self.calibration = np.linalg.solve(shift, e) / gains[None, :]

    def stand_gains(self, n: int, rotor_hz: float) -> np.ndarray:
        """Dynamic amplification of each hub load (6,) at n/rev through its stand mode.

        ``H = 1 / (1 - r^2 + 2 i zeta r)``, ``r = n f_rot / f_mode`` (single-degree-of-freedom
        base response); 1 for a load whose mode is rigid (0 Hz).
        """
        out = np.ones(6, dtype=complex)
        for k, (hz, zeta) in enumerate(self.load_modes):
            if hz > 0:
                r = n * rotor_hz / hz
                out[k] = 1.0 / (1.0 - r * r + 2j * zeta * r)
        return out

    def stand_gain(self, n: int, rotor_hz: float, load: int = 2) -> complex:
        """The amplification of one hub load (LOADS index, Fz by default) at n/rev."""
        return complex(self.stand_gains(n, rotor_hz)[load])

    def dynamic(self, harmonics: np.ndarray, rotor_hz: float) -> np.ndarray:
        """Hub-load harmonics (6, 2K+1) as the balance feels them through the stand modes.

        For ``x = c cos n psi + s sin n psi``: ``c' - i s' = H (c - i s)``. Real
        arithmetic on c and s, so complex-step inputs pass through.
        """
        if all(hz <= 0 for hz, _ in self.load_modes):
            return harmonics
        out = harmonics.copy()
        for n in range(1, (harmonics.shape[-1] - 1) // 2 + 1):
            h = self.stand_gains(n, rotor_hz)
            c, s = harmonics[..., 2 * n - 1], harmonics[..., 2 * n]
            out[..., 2 * n - 1] = h.real * c + h.imag * s
            out[..., 2 * n] = h.real * s - h.imag * c
        return out

    @property
    def names(self) -> list[str]:
        """Transducer (channel) names, in reading order."""
        return [t.name for t in self.transducers]

    def header(self) -> dict:
        """The header ``balance`` entry (loads, transducers, calibration)."""
        return {"loads": ["Fx", "Fy", "Fz", "Mx", "My", "Mz"],
                "transducers": self.names,
                "calibration": [[float(v) for v in row] for row in self.calibration],
                "hub_height_m": self.hub_height_m}
