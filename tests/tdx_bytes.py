"""Build ``.tdx`` files byte by byte from the spec with ``struct``, independently of the
project's writer, so that reader and writer cannot share a mistake."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np

SYNC = b"REV1"


def header_dict(S=64, channels=("Z1", "Z2"), scale=0.01, **extra):
    h = {
        "format": "tedas-like", "version": 1, "samples_per_rev": S,
        "start_utc": "2026-01-01T00:00:00.000Z", "test_point": "TP1",
        "rotor": {"blades": 4, "radius_m": 2.0, "nominal_hz": 17.5, "speed_tolerance": 0.01},
        "channels": [{"name": n, "unit": "N", "scale": scale, "offset": 0.0, "kind": "balance"}
                     for n in channels],
        "controls": {"theta0_deg": 6.0, "offsets_deg": [0.0, 0.0, 0.0, 0.0]},
    }
    h.update(extra)
    return h


def preamble(header) -> bytes:
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    return b"TEDASX01" + struct.pack("<II", len(raw), zlib.crc32(raw)) + raw


def block(rev_index, samples, t_pulse_ns=None, period_ns=57142857, status=0) -> bytes:
    """One block; ``samples`` is an int16 array (S, C)."""
    if t_pulse_ns is None:
        t_pulse_ns = rev_index * period_ns
    body = struct.pack("<IQIHH", rev_index, t_pulse_ns, period_ns, status, 0)
    body += np.asarray(samples, dtype="<i2").tobytes()
    return SYNC + body + struct.pack("<I", zlib.crc32(body))


def sine_counts(S, C, rev, amp=1000):
    """Counts with channel i holding amp*(i+1)*cos(psi) + 100*rev (so revolutions differ)."""
    psi = 2 * np.pi * np.arange(S) / S
    x = np.stack([amp * (i + 1) * np.cos(psi) + 100 * rev for i in range(C)], axis=1)
    return np.round(x).astype(np.int16)
