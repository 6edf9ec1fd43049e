"""The recording object every reader returns, whatever the file format.

A :class:`Recording` holds the header, the channel table, the per-revolution index arrays
and a damage report; the samples themselves stay in the file and are read on demand
(:meth:`Recording.counts`, :meth:`Recording.physical`, :meth:`Recording.iter_chunks`), so
a recording of any size can be opened in bounded memory. Recordings pickle cleanly (no
open file handles), so analysis can be mapped over a cluster unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from hhcctl.errors import FormatError, InputError

__all__ = [
    "Channel",
    "DamageReport",
    "Recording",
    "SampleSource",
    "ArraySource",
    "STATUS_OVERRANGE",
    "STATUS_PULSE_INTERPOLATED",
    "STATUS_SPEED_TOLERANCE",
]

#: Status bit 0: an ADC channel over-ranged in this revolution.
STATUS_OVERRANGE = 1 << 0
#: Status bit 1: the 1/rev pulse was missing and interpolated.
STATUS_PULSE_INTERPOLATED = 1 << 1
#: Status bit 2: the rotor speed left the header's speed tolerance.
STATUS_SPEED_TOLERANCE = 1 << 2


@dataclass(frozen=True)
class Channel:
    """One recorded channel.

    Attributes
    ----------
    name : str
        Unique channel name (``"Z1"``).
    unit : str
        Physical unit of ``counts * scale + offset`` (``"N"``).
    scale : float
        Physical units per ADC count.
    offset : float
        Physical value at zero counts.
    kind : str
        ``"balance"``, ``"pitch"`` or ``"other"``.
    meta : dict
        Every other key of the channel's header entry (``azimuth_deg``, ``blade``, ...).
    """

    name: str
    unit: str
    scale: float
    offset: float
    kind: str = "other"
    meta: dict = field(default_factory=dict)


@dataclass
class DamageReport:
    """What a reader found wrong with a file it could still read.

    Attributes
    ----------
    damaged_blocks : int
        Blocks that began with a sync word but failed their CRC (or had a wrong sync word
        where a block was expected); skipped.
    lost_regions : int
        Contiguous byte ranges skipped while resynchronising.
    lost_bytes : int
        Bytes skipped in those ranges (not counting a truncated tail).
    lost_revolutions : int
        Revolutions lost to damage, from the rev_index jump across each lost region (at
        least one per damaged block).
    truncated : bool
        The file ends inside a block.
    truncated_bytes : int
        Bytes of that incomplete last block.
    gaps : int
        Jumps in rev_index between consecutive intact blocks where the file itself is not
        damaged: revolutions the DAQ dropped.
    dropped_revolutions : int
        Revolutions missing in those gaps.
    flagged_revolutions : list of int
        rev_index of every revolution with a status bit set or an over-range sample.
    overrange_revolutions : list of int
        rev_index of every revolution with at least one saturated sample.
    """

    damaged_blocks: int = 0
    lost_regions: int = 0
    lost_bytes: int = 0
    lost_revolutions: int = 0
    truncated: bool = False
    truncated_bytes: int = 0
    gaps: int = 0
    dropped_revolutions: int = 0
    flagged_revolutions: list = field(default_factory=list)
    overrange_revolutions: list = field(default_factory=list)

    @property
    def clean(self) -> bool:
        """True when nothing was lost, dropped or flagged."""
        return not (self.damaged_blocks or self.lost_bytes or self.truncated or self.gaps
                    or self.flagged_revolutions)

    def summary(self) -> str:
        """One line for humans, e.g. ``"2 damaged blocks, 0 bytes lost, truncated"``."""
        if self.clean:
            return "intact"
        parts = []
        if self.damaged_blocks:
            parts.append(f"{self.damaged_blocks} damaged block(s)")
        if self.lost_bytes:
            parts.append(f"{self.lost_bytes} byte(s) lost in {self.lost_regions} region(s), "
                         f"{self.lost_revolutions} revolution(s) lost")
        if self.truncated:
            parts.append(f"truncated ({self.truncated_bytes} byte(s) of an incomplete block)")
        if self.gaps:
            parts.append(f"{self.gaps} rev_index gap(s), {self.dropped_revolutions} "
                         "revolution(s) dropped by the DAQ")
        if self.flagged_revolutions:
            parts.append(f"{len(self.flagged_revolutions)} flagged revolution(s)")
        return ", ".join(parts)


class SampleSource:
    """Where a recording's samples live; subclasses read ``(R, S, C)`` int16 counts.

    A source must be picklable: it holds a path and offsets, never an open file.
    """

    def read(self, positions: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        """Counts of the revolutions at ``positions`` (indices into the intact list)."""
        raise NotImplementedError


class ArraySource(SampleSource):
    """Samples already in memory (a simulation, a test)."""

    def __init__(self, counts: np.ndarray):
        self._counts = np.ascontiguousarray(counts, dtype=np.int16)

    def read(self, positions: np.ndarray) -> np.ndarray:
        return self._counts[positions]


@dataclass
class Recording:
    """A rotor-synchronous recording: header, channels, per-revolution index, damage.

    Attributes
    ----------
    path : str
        The file it was read from.
    header : dict
        The JSON header as written, unknown keys included.
    samples_per_rev : int
        S, samples per revolution.
    channels : list of Channel
        The channel table, in the file's channel order.
    rev_index, t_pulse_ns, period_ns, status : ndarray
        Per intact revolution, in file order: DAQ revolution counter (u4), 1/rev pulse
        time in ns after ``start_utc`` (u8), revolution period in ns (u4), status bits
        (u2).
    overrange : ndarray of bool, shape (R, C)
        True where a revolution has a saturated sample on a channel.
    damage : DamageReport
        What was lost or flagged.
    source : SampleSource
        Reads the samples on demand.
    """

    path: str
    header: dict
    samples_per_rev: int
    channels: list
    rev_index: np.ndarray
    t_pulse_ns: np.ndarray
    period_ns: np.ndarray
    status: np.ndarray
    overrange: np.ndarray
    damage: DamageReport
    source: SampleSource

    # -- header views ---------------------------------------------------------------
    @property
    def n_revolutions(self) -> int:
        """Number of intact revolutions."""
        return int(self.rev_index.shape[0])

    @property
    def channel_names(self) -> list[str]:
        """Channel names in file order."""
        return [c.name for c in self.channels]

    @property
    def controls(self) -> dict:
        """The header's ``controls``: what the META system applied for the whole recording."""
        return self.header.get("controls", {})

    @property
    def test_point(self) -> str | None:
        """The header's test point id, if any."""
        return self.header.get("test_point")

    @property
    def start_utc(self) -> str:
        """Recording start, UTC ISO 8601."""
        return self.header.get("start_utc", "")

    @property
    def blades(self) -> int:
        """Number of blades N_b."""
        return int(self.header["rotor"]["blades"])

    @property
    def nominal_hz(self) -> float:
        """Nominal rotor frequency in Hz."""
        return float(self.header["rotor"]["nominal_hz"])

    @property
    def calibration(self) -> tuple[list[str], list[str], np.ndarray] | None:
        """``(loads, transducers, C)`` of the balance, or None without a calibration.

        ``C`` has shape ``(len(loads), len(transducers))`` and maps the transducers'
        physical values to hub loads (conventions.md).
        """
        bal = self.header.get("balance")
        if not isinstance(bal, dict) or "calibration" not in bal:
            return None
        loads = list(bal.get("loads", ["Fx", "Fy", "Fz", "Mx", "My", "Mz"]))
        transducers = list(bal.get("transducers", []))
        try:
            cal = np.asarray(bal["calibration"], dtype=float)
        except (TypeError, ValueError):
            raise FormatError("balance.calibration is not a numeric matrix", self.path,
                              fault="calibration") from None
        if cal.shape != (len(loads), len(transducers)):
            raise FormatError(f"balance.calibration has shape {cal.shape}, expected "
                              f"({len(loads)}, {len(transducers)})", self.path,
                              fault="calibration")
        missing = [t for t in transducers if t not in self.channel_names]
        if missing:
            raise FormatError(f"balance transducer(s) {', '.join(missing)} are not channels",
                              self.path, fault="calibration")
        return loads, transducers, cal

    @property
    def scale(self) -> np.ndarray:
        """Per-channel scale, physical units per count, shape (C,)."""
        return np.array([c.scale for c in self.channels], dtype=float)

    @property
    def offset(self) -> np.ndarray:
        """Per-channel offset, physical units, shape (C,)."""
        return np.array([c.offset for c in self.channels], dtype=float)

    # -- samples --------------------------------------------------------------------
    def _positions(self, revs) -> np.ndarray:
        if revs is None:
            return np.arange(self.n_revolutions)
        if isinstance(revs, slice):
            return np.arange(self.n_revolutions)[revs]
        return np.asarray(revs, dtype=np.int64)

    def channel_indices(self, channels) -> list[int]:
        """Indices of the named channels; InputError for an unknown name."""
        if channels is None:
            return list(range(len(self.channels)))
        pos = self._channel_positions
        out = []
        for name in channels:
            if name not in pos:
                names = self.channel_names
                shown = ", ".join(names[:20]) + (f", ... ({len(names)} in all)"
                                                 if len(names) > 20 else "")
                raise InputError(f"no channel {name!r} (channels: {shown})", self.path)
            out.append(pos[name])
        return out

    @property
    def _channel_positions(self) -> dict:
        # Built once per recording (a dict lookup per name: linear in the channel count).
        cached = self.__dict__.get("_channel_pos")
        if cached is None or len(cached) != len(self.channels):
            cached = {c.name: i for i, c in enumerate(self.channels)}
            self.__dict__["_channel_pos"] = cached
        return cached

    def counts(self, revs=None, channels=None) -> np.ndarray:
        """Raw ADC counts, int16, shape (R, S, C).

        Parameters
        ----------
        revs : slice or array of int, optional
            Positions among the intact revolutions; all by default.
        channels : list of str, optional
            Channel names; all by default.
        """
        data = self.source.read(self._positions(revs))
        if channels is not None:
            data = data[:, :, self.channel_indices(channels)]
        return data

    def physical(self, revs=None, channels=None) -> np.ndarray:
        """Physical values ``counts * scale + offset``, float64, shape (R, S, C)."""
        idx = self.channel_indices(channels)
        data = self.counts(revs, channels).astype(np.float64)
        data *= self.scale[idx]
        data += self.offset[idx]
        return data

    def iter_chunks(self, revs_per_chunk: int = 256, revs=None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield ``(positions, counts)`` in chunks of at most ``revs_per_chunk`` revolutions.

        Memory stays bounded by one chunk whatever the file size.
        """
        pos = self._positions(revs)
        for start in range(0, len(pos), max(1, int(revs_per_chunk))):
            p = pos[start:start + revs_per_chunk]
            yield p, self.source.read(p)
