"""Random identification schedules within the actuator limits.

The source paper's automatic identification cycle applies random control settings within
the controller limits and records each once the transients have died down. A schedule is
a list of such points drawn uniformly over

* ``box``: every control in ``[-delta, delta]``;
* ``l1``: per HHC harmonic the diamond ``|theta_nc| + |theta_ns| <= delta``;
* ``circle``: per HHC harmonic the disc ``sqrt(theta_nc^2 + theta_ns^2) <= delta``.

In tracking mode every control is its own group, so the three shapes coincide.
``zero_sum`` (tracking only) draws uniformly over the box's slice ``sum_b dtheta_0b = 0``
(thrust held to first order) by rejection, which keeps the density uniform on the slice.
Note that zero-sum points never excite the common (collective) direction, so they cannot
identify T column by column (docs/tmatrix.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hhcctl.errors import InputError
from hhcctl.atomic_files import write_json_atomic
from hhcctl.controls import control_labels, controls_fragment
from hhcctl.input_files import load_json

__all__ = ["Schedule", "make_schedule", "read_schedule", "SHAPES"]

SHAPES = ("box", "l1", "circle")
FORMAT = "hhcctl-schedule"


@dataclass
class Schedule:
    """A random identification schedule.

    Attributes
    ----------
    mode : str
    labels : list of str
        Control labels.
    points : ndarray, shape (N, n)
        Control vectors, deg.
    limit_deg : float
    shape : str
    zero_sum : bool
    seed : int or None
    """

    mode: str
    labels: list
    points: np.ndarray
    limit_deg: float
    shape: str
    zero_sum: bool = False
    seed: int | None = None
    thrust_compensation: bool = False
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        """The schedule document (docs/tmatrix.md)."""
        return {
            "format": FORMAT,
            "version": 1,
            "mode": self.mode,
            "labels": list(self.labels),
            "limit_deg": float(self.limit_deg),
            "shape": self.shape,
            "zero_sum": bool(self.zero_sum),
            "seed": self.seed,
            "points_deg": [[float(v) for v in row] for row in self.points],
            "controls": [controls_fragment(self.mode, row, self.thrust_compensation)
                         for row in self.points],
        }

    def write(self, path) -> str:
        """Write atomically; return the SHA-256."""
        return write_json_atomic(path, self.to_json())

    def controls(self, k: int) -> dict:
        """The header-``controls`` fragment of point ``k`` (0-based)."""
        return controls_fragment(self.mode, self.points[k], self.thrust_compensation)


def read_schedule(path) -> Schedule:
    """Read a schedule file written by :meth:`Schedule.write` (``hhcctl excite``).

    Raises
    ------
    InputError
        Missing or unreadable file, not a schedule, points of the wrong shape.
    """
    import math

    # Bounded like every input: a regular file, a size and nesting cap, finite numbers.
    doc, _ = load_json(path, what="a JSON schedule")
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InputError(f"not a schedule (format is not {FORMAT!r}; write one with "
                         "hhcctl excite)", str(path))
    mode = doc.get("mode")
    labels = doc.get("labels")
    pts = doc.get("points_deg")
    if mode not in ("tracking", "hhc") or not isinstance(labels, list) or not isinstance(pts, list):
        raise InputError("schedule needs mode, labels and points_deg", str(path))
    try:
        arr = np.asarray(pts, dtype=float)
    except (TypeError, ValueError):
        raise InputError("points_deg must be a list of number lists", str(path)) from None
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] != len(labels) or not np.isfinite(arr).all():
        raise InputError(f"points_deg must be N x {len(labels)} finite numbers, got shape "
                         f"{arr.shape}", str(path))
    controls = doc.get("controls") or [{}]
    tc = bool(isinstance(controls[0], dict) and controls[0].get("thrust_compensation"))
    limit = doc.get("limit_deg")
    return Schedule(mode=mode, labels=[str(x) for x in labels], points=arr,
                    limit_deg=float(limit) if isinstance(limit, (int, float)) and math.isfinite(limit) else float("nan"),
                    shape=str(doc.get("shape", "box")), zero_sum=bool(doc.get("zero_sum")),
                    seed=doc.get("seed"), thrust_compensation=tc)


def _zero_sum_box(rng, n_points, n, delta):
    out = np.empty((0, n))
    # rejection: the first n-1 coordinates uniform, the last fixed by the sum; the map is
    # linear with a constant Jacobian, so accepted points are uniform on the slice
    while out.shape[0] < n_points:
        m = max(64, 4 * (n_points - out.shape[0]))
        head = rng.uniform(-delta, delta, size=(m, n - 1))
        last = -head.sum(axis=1, keepdims=True)
        ok = np.abs(last[:, 0]) <= delta
        out = np.vstack([out, np.hstack([head, last])[ok]])
    return out[:n_points]


def make_schedule(mode: str, limit: float, points: int, *, shape: str | None = None,
                  zero_sum: bool = False, seed: int | None = None, n_blades: int = 4,
                  thrust_compensation: bool = False) -> Schedule:
    """Draw a random identification schedule.

    Parameters
    ----------
    mode : {"tracking", "hhc"}
    limit : float
        delta, deg (> 0).
    points : int
        Number of points (>= 1).
    shape : {"box", "l1", "circle"}, optional
        Region; default ``"box"`` for tracking and ``"l1"`` (the paper's limit) for HHC.
    zero_sum : bool
        Tracking only: offsets that sum to zero.
    seed : int, optional
        Seed of numpy's default generator (reproducible schedules).
    n_blades : int
    thrust_compensation : bool
        Recorded in each point's controls fragment.

    Returns
    -------
    Schedule
    """
    if mode not in ("tracking", "hhc"):
        raise InputError(f"mode must be 'tracking' or 'hhc', got {mode!r}")
    if not (limit > 0 and np.isfinite(limit)):
        raise InputError(f"limit must be a positive number of degrees, got {limit}")
    if points < 1:
        raise InputError(f"need at least one point, got {points}")
    shape = shape or ("box" if mode == "tracking" else "l1")
    if shape not in SHAPES:
        raise InputError(f"shape must be one of {', '.join(SHAPES)}, got {shape!r}")
    if zero_sum and mode != "tracking":
        raise InputError("--zero-sum applies to tracking mode only")
    if zero_sum and n_blades < 2:
        raise InputError("--zero-sum needs at least two blades")
    labels = control_labels(mode, n_blades)
    rng = np.random.default_rng(seed)
    n = len(labels)
    if mode == "tracking" or shape == "box":
        if zero_sum:
            pts = _zero_sum_box(rng, points, n, limit)
        else:
            pts = rng.uniform(-limit, limit, size=(points, n))
    elif shape == "l1":
        # a rotated square: (u, v) uniform in [-1, 1]^2 maps onto |c| + |s| <= 1
        u = rng.uniform(-1.0, 1.0, size=(points, n // 2, 2))
        c = 0.5 * limit * (u[..., 0] + u[..., 1])
        s = 0.5 * limit * (u[..., 0] - u[..., 1])
        pts = np.stack([c, s], axis=-1).reshape(points, n)
    else:
        r = limit * np.sqrt(rng.uniform(0.0, 1.0, size=(points, n // 2)))
        phi = rng.uniform(0.0, 2 * np.pi, size=(points, n // 2))
        pts = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1).reshape(points, n)
    return Schedule(mode=mode, labels=labels, points=pts, limit_deg=float(limit),
                    shape=shape, zero_sum=bool(zero_sum), seed=seed,
                    thrust_compensation=thrust_compensation)
