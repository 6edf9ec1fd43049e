"""Recordings of a known linear plant, for identification and solve tests.

Z1..Z4 carry a 1/rev force whose coefficients are exactly ``F0 + T gamma`` (plus optional
noise per revolution), written as TEDAS-like files with the controls in the header.
"""

from __future__ import annotations

import numpy as np

from hhcctl.formats.tedas import write_tdx

ROWS = [f"Z{i}.1{c}" for i in range(1, 5) for c in "cs"]


def tracking_plant(seed=0):
    """(T, F0): blade b's offset spins a 1/rev force at its azimuth; 130 N imbalance."""
    rng = np.random.default_rng(seed)
    T = np.zeros((8, 4))
    for b in range(4):
        for i in range(4):
            ang = 2 * np.pi * b / 4 - np.deg2rad(45 + 90 * i)
            T[2 * i:2 * i + 2, b] = 420.0 * np.array([np.cos(ang), np.sin(ang)])
    T *= 1 + 0.05 * rng.normal(size=T.shape)
    F0 = np.zeros(8)
    for i in range(4):
        ang = np.deg2rad(30 - 90 * i)
        F0[2 * i:2 * i + 2] = 131.0 * np.array([np.cos(ang), np.sin(ang)])
    return T, F0


def write_recording(path, coeffs, gamma, *, start_utc="2026-01-01T00:00:00.000Z",
                    revs=12, S=64, noise=0.0, drift=0.0, seed=0, mode="tracking",
                    thrust_compensation=False, mean=375.0):
    """Write Z1..Z4 with 1/rev coefficients ``coeffs`` (8,) and controls ``gamma``."""
    rng = np.random.default_rng(seed)
    psi = 2 * np.pi * np.arange(S) / S
    scale = 0.05
    x = np.empty((revs, S, 4))
    for i in range(4):
        c, s = coeffs[2 * i], coeffs[2 * i + 1]
        ramp = 1.0 + drift * np.linspace(-1, 1, revs)[:, None]
        x[:, :, i] = mean + ramp * (c * np.cos(psi) + s * np.sin(psi))[None, :]
    x += noise * rng.normal(size=x.shape)
    counts = np.round(x / scale).astype(np.int16)
    controls = {"theta0_deg": 6.0, "theta1c_deg": 0.0, "theta1s_deg": 0.0,
                "offsets_deg": [0.0] * 4,
                "hhc_deg": {str(n): [0.0, 0.0] for n in range(2, 6)},
                "thrust_compensation": thrust_compensation}
    if mode == "tracking":
        controls["offsets_deg"] = [float(v) for v in gamma]
    else:
        controls["hhc_deg"] = {str(n): [float(gamma[2 * (n - 2)]), float(gamma[2 * (n - 2) + 1])]
                               for n in range(2, 6)}
    header = {
        "format": "tedas-like", "version": 1, "samples_per_rev": S,
        "start_utc": start_utc, "test_point": "TP-syn",
        "rotor": {"blades": 4, "radius_m": 2.0, "nominal_hz": 17.5, "speed_tolerance": 0.01},
        "channels": [{"name": f"Z{i}", "unit": "N", "scale": scale, "offset": 0.0,
                      "kind": "balance", "azimuth_deg": 45.0 + 90 * (i - 1), "radius_m": 0.12}
                     for i in range(1, 5)],
        "controls": controls,
    }
    write_tdx(path, header, counts)
    return path


def write_schedule(folder, T, F0, points, *, noise=0.0, prefix="id", **kw):
    """One recording per point of ``points`` (N, n); returns the paths in time order."""
    paths = []
    for j, g in enumerate(points):
        p = folder / f"{prefix}_{j:03d}.tdx"
        write_recording(p, F0 + T @ g, g, start_utc=f"2026-01-01T00:{j // 60:02d}:{j % 60:02d}.000Z",
                        noise=noise, seed=j, **kw)
        paths.append(p)
    return paths
