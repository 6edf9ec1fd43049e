"""Beddoes' prescribed tip-vortex wake: the higher-harmonic induced inflow of forward flight.

Each blade trails a tip vortex whose strength is the blade's bound circulation at the
shedding azimuth (at ``x_gamma`` = 0.9 R, near the peak of the bound circulation). Its
geometry is prescribed (Beddoes, "A wake model for high resolution airloads", 1985;
Leishman, *Principles of Helicopter Aerodynamics*, ch. 10, "Beddoes's generalized wake
model"): an element shed at azimuth ``psi_v`` and of age ``phi`` lies, in units of R, at
``x = cos psi_v + mu phi`` (downstream), ``y = sin psi_v``, and descends with the local
inflow of Beddoes' distribution, ``lambda = lambda_fs + lambda_0 (1 + E x - E |y|^3)``
over the disc and ``lambda_fs + 2 lambda_0 (1 - E |y|^3)`` behind it, ``E = chi/2`` (the
value Leishman recommends), ``tan chi = mu / lambda``; the descent is integrated along
the element's path. The geometry is fixed by the trim condition (a prescribed wake: the
strengths follow the controls, the geometry does not).

The induced velocity at the blade stations is the Biot-Savart law over straight
segments, regularised with a Scully-type core of radius ``core`` (a numerical core of
0.05 R, wider than the physical one, so that a 64-point azimuth grid samples it
smoothly). The blade's own elastic motion changes its distance from the vortices: the
higher-harmonic (2/rev and above) flap deflection ``z'`` of each station, relative to the
tip-path plane that the prescribed geometry refers to, adds ``z' dG/dz Gamma`` to the
induced inflow (first order in the miss-distance change; this is what makes the
vibratory response to HHC nonlinear). The mean and first-harmonic linear part of the wake's inflow (the span of
1, x sin psi, x cos psi) is removed on each blade, because Pitt-Peters' states already
carry it (:mod:`hhcctl.hil.inflow`); what is added is the non-uniform, higher-harmonic
remainder.

Written by hand: the geometry and the segment law are short and specific to the
collocation grid, and no maintained Python package provides a prescribed rotor wake.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["PrescribedWake", "wake_geometry", "segment_normal_velocity"]


def wake_geometry(mu: float, lam_fs: float, lam0: float, n_psi: int, n_age: int,
                  sub: int = 8) -> np.ndarray:
    """Tip-vortex points of one blade, (n_psi, n_age + 1, 3) in units of R.

    Row i is the vortex of a blade now at azimuth psi_i; column a the point of age
    a * 2 pi / n_psi (column 0 at the blade tip). z is up (descent negative).
    """
    lam = lam_fs + lam0
    chi = math.atan2(mu, lam)
    e = 0.5 * chi
    psi = 2 * np.pi * np.arange(n_psi) / n_psi
    dphi = 2 * np.pi / n_psi / sub
    ages = np.arange(n_age * sub + 1) * dphi                      # fine ages
    psi_v = psi[:, None] - ages[None, :]
    x = np.cos(psi_v) + mu * ages[None, :]
    y = np.sin(psi_v)
    inside = x ** 2 + y ** 2 < 1.0
    ay3 = np.abs(y) ** 3
    rate = np.where(inside, lam0 * (1 + e * x - e * ay3), 2 * lam0 * (1 - e * ay3))
    rate = lam_fs + np.where((~inside) & (x < 0), lam0, rate)    # upstream of the disc
    z = -np.concatenate([np.zeros((n_psi, 1)),
                         np.cumsum(0.5 * (rate[:, 1:] + rate[:, :-1]) * dphi, axis=1)], axis=1)
    pts = np.stack([x, y, z], axis=-1)
    return pts[:, ::sub]


def segment_normal_velocity(p: np.ndarray, a: np.ndarray, b: np.ndarray, core: float) -> np.ndarray:
    """Downward (-z) velocity at points p from unit-strength segments a -> b (Biot-Savart).

    Broadcasting over leading axes; the last axis is xyz. Scully-type core: the
    denominator |r1 x r2|^2 + (core |r0|)^2.
    """
    r1 = p - a
    r2 = p - b
    r0 = b - a
    cx = r1[..., 1] * r2[..., 2] - r1[..., 2] * r2[..., 1]
    cy = r1[..., 2] * r2[..., 0] - r1[..., 0] * r2[..., 2]
    cz = r1[..., 0] * r2[..., 1] - r1[..., 1] * r2[..., 0]
    n1 = np.sqrt(np.sum(r1 * r1, axis=-1))
    n2 = np.sqrt(np.sum(r2 * r2, axis=-1))
    l2 = np.sum(r0 * r0, axis=-1)
    dot = np.sum(r0 * (r1 / n1[..., None] - r2 / n2[..., None]), axis=-1)
    den = cx ** 2 + cy ** 2 + cz ** 2 + core ** 2 * l2
    return -cz * dot / (4 * np.pi * den)


class PrescribedWake:
    """Influence of the blades' tip vortices on the blade stations.

    Parameters
    ----------
    mu, lam_fs, lam0 : float
        Advance ratio, free-stream and mean induced inflow ratio of the trim.
    psi_shift : int
        Grid points between blades (n_psi / N_b).
    n_psi : int
    n_blades : int
    x : ndarray (Nr,)
        Blade stations, r/R.
    revs : float
        Wake age kept, revolutions.
    core : float
        Core radius, R.
    load_functionals : ndarray (3, n_psi * Nr), optional
        Thrust, roll and pitch-moment functionals of an inflow field: remove the
        Pitt-Peters span so that these vanish on the remainder (None: least squares).
    near_age_deg : float
        A blade's own vortex younger than this is left out (its near wake is the tip
        loss of the lifting line).

    Attributes
    ----------
    influence : ndarray (n_blades, n_psi * Nr, n_psi)
        ``influence[d] @ gamma_{b+d}`` is blade b's induced inflow ratio (flattened
        (psi, station), down +) per circulation of blade b + d, Gamma / (Omega R^2).
    """

    def __init__(self, mu, lam_fs, lam0, psi_shift, n_psi, n_blades, x, revs=1.5,
                 core=0.05, near_age_deg=30.0, load_functionals=None):
        n_age = int(round(revs * n_psi))
        geo = wake_geometry(mu, lam_fs, lam0, n_psi, n_age)          # (N, A+1, 3)
        nr = x.size
        psi = 2 * np.pi * np.arange(n_psi) / n_psi
        infl = np.zeros((n_blades, n_psi, nr, n_psi))
        infl_z = np.zeros_like(infl)
        dz = 1e-3
        near = int(math.ceil(math.radians(near_age_deg) / (2 * np.pi / n_psi)))
        for d in range(n_blades):
            # Blade b at psi_i; vortex of blade b+d, which is now at psi_i + 2 pi d / N_b.
            src = np.roll(geo, -d * psi_shift, axis=0)               # row i: blade b+d now
            pts = np.stack([x[None, :] * np.cos(psi)[:, None], x[None, :] * np.sin(psi)[:, None],
                            np.zeros((n_psi, nr))], axis=-1)        # (N, Nr, 3)
            a = src[:, None, :-1, :]
            b = src[:, None, 1:, :]
            v = segment_normal_velocity(pts[:, :, None, :], a, b, core)   # (N, Nr, A)
            up = pts.copy()
            up[..., 2] += dz
            vz = (segment_normal_velocity(up[:, :, None, :], a, b, core) - v) / dz
            if d == 0:
                v[:, :, :near] = 0.0
                vz[:, :, :near] = 0.0
            # Segment between ages a and a+1 carries the circulation shed at age a + 1/2:
            # take the mean of the strengths at the two ends (grid indices i+d*shift-a).
            for age in range(n_age):
                for k, wgt in ((age, 0.5), (age + 1, 0.5)):
                    col = (np.arange(n_psi) + d * psi_shift - k) % n_psi
                    where = (np.arange(n_psi)[:, None], np.arange(nr)[None, :], col[:, None])
                    np.add.at(infl[d], where, wgt * v[:, :, age])
                    np.add.at(infl_z[d], where, wgt * vz[:, :, age])
        # Remove what Pitt-Peters carries: the span of (1, x sin psi, x cos psi) per blade,
        # by least squares, or (load_functionals G, (3, n_psi * Nr)) obliquely along that
        # span so that the remainder has no first-order thrust, roll or pitch moment,
        # G (field - B c) = 0: the wake then adds harmonics, not lift.
        basis = np.stack([np.ones((n_psi, nr)), x[None, :] * np.sin(psi)[:, None],
                          x[None, :] * np.cos(psi)[:, None]], axis=-1).reshape(-1, 3)
        if load_functionals is None:
            coef = np.linalg.pinv(basis)
        else:
            g = np.asarray(load_functionals, dtype=float)
            coef = np.linalg.solve(g @ basis, g)
        self._basis, self._basis_pinv = basis, coef
        flat = infl.reshape(n_blades, n_psi * nr, n_psi)
        self.influence = flat - np.einsum("pc,dck->dpk", basis,
                                          np.einsum("cq,dqk->dck", self._basis_pinv, flat))
        #: d influence / d z of the evaluation point (per R): the miss-distance sensitivity
        self.influence_z = infl_z.reshape(n_blades, n_psi * nr, n_psi)
        self.geometry = geo

    def project(self, field: np.ndarray) -> np.ndarray:
        """The part of a flattened (psi, station) field in (1, x sin psi, x cos psi) that
        Pitt-Peters carries (least squares, or along the load functionals)."""
        return self._basis @ (self._basis_pinv @ field)
