"""A small stand-in plant with the :class:`hhcctl.hil.plant.RotorPlant` interface.

Linear and noise-free so rig tests can predict its output exactly: the 1/rev of every
Z transducer is ``base + G @ offsets`` (N), and the plant is "settled" two revolutions
after its last change of controls.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

S = 256
NB = 4
SCALE = 0.01


@dataclass
class Revs:
    counts: np.ndarray
    rev_index: np.ndarray
    t_pulse_ns: np.ndarray
    period_ns: np.ndarray
    status: np.ndarray


class FakePlant:
    """Noise-free linear plant: Z_i 1/rev cosine = 100 + 200 * offset of blade i (N)."""

    def __init__(self, scenario=None, seed=None):
        self.controls = {"theta0_deg": 6.0, "theta1c_deg": 0.0, "theta1s_deg": 0.0,
                         "offsets_deg": [0.0] * NB,
                         "hhc_deg": {n: [0.0, 0.0] for n in ("2", "3", "4", "5")},
                         "thrust_compensation": False}
        self._rev = 0
        self._since_change = 10
        self.set_calls = 0
        self.stopped = 0
        self.period_ns = int(round(1e9 / 17.5))
        self._psi = 2 * np.pi * np.arange(S) / S

    @property
    def settled(self) -> bool:
        return self._since_change >= 2

    def set_controls(self, controls):
        self.controls = copy.deepcopy(controls)
        self._since_change = 0
        self.set_calls += 1

    def stop(self):
        self.controls["offsets_deg"] = [0.0] * NB
        self.controls["hhc_deg"] = {n: [0.0, 0.0] for n in ("2", "3", "4", "5")}
        self._since_change = 0
        self.stopped += 1

    def expected_h1c(self) -> np.ndarray:
        return 100.0 + 200.0 * np.array(self.controls["offsets_deg"])

    def run(self, n_revs):
        amp = self.expected_h1c()
        z = amp[None, :] * np.cos(self._psi)[:, None] + 20.0 * np.sin(NB * self._psi)[:, None]
        counts = np.round(z / SCALE).astype(np.int16)
        counts = np.broadcast_to(counts, (n_revs, S, NB)).copy()
        idx = np.arange(self._rev, self._rev + n_revs)
        self._rev += n_revs
        self._since_change += n_revs
        return Revs(counts, idx.astype(np.uint32), (idx * self.period_ns).astype(np.uint64),
                    np.full(n_revs, self.period_ns, np.uint32), np.zeros(n_revs, np.uint16))

    def header(self, test_point=None):
        h = {"format": "tedas-like", "version": 1, "samples_per_rev": S,
             "start_utc": "2026-01-01T00:00:00.000Z",
             "rotor": {"blades": NB, "radius_m": 2.0, "nominal_hz": 17.5, "speed_tolerance": 0.01},
             "channels": [{"name": f"Z{i + 1}", "unit": "N", "scale": SCALE, "offset": 0.0,
                           "kind": "balance", "azimuth_deg": 45.0 + 90.0 * i, "radius_m": 0.12}
                          for i in range(NB)],
             "controls": copy.deepcopy(self.controls)}
        if test_point is not None:
            h["test_point"] = test_point
        return h
