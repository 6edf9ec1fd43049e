"""Resampling a time-sampled channel onto the azimuth grid, with the band limit handled.

The output takes S samples per revolution, a rate of ``S * f`` that follows the rotor
speed ``f``. Interpolating a source sampled faster than that would fold everything above
the output's Nyquist frequency ``S * f / 2`` onto the harmonics, so a source whose own
Nyquist frequency is above ``S * f_min / 2`` (``f_min`` the slowest revolution imported)
is first low-passed: a linear-phase Kaiser-window FIR (scipy.signal.firwin, 80 dB stop
band), pass band to ``0.45 * S * f_min``, stop band from ``0.5 * S * f_min``, applied
without phase shift (the taps are centred on each sample) by FFT convolution, over the
samples of each chunk plus half the filter length on either side, so chunks join without
seams. The filtered signal is then interpolated linearly at the sample times: for the
harmonics analysed (tens per revolution, a few hundred Hz) against a source rate of tens
of kHz, the attenuation of linear interpolation is below 1e-5.

The filter assumes equally spaced samples: a time base with jitter (an MDF master read
from the file) is filtered as if sampled at its mean rate, which moves the filter's edges
by the jitter's fraction and leaves the harmonics of interest untouched.

A source sampled slower than the output needs no filter but cannot hold what it never
sampled: harmonics above ``0.45 * f_s / f_max`` (its Nyquist frequency, less the DAQ's own
anti-alias roll-off, at the fastest revolution) are not trustworthy. :class:`BandLimit`
says which harmonic is the highest to trust either way; the importer writes it into the
header and warns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BandLimit", "band_limit", "resample_channel"]

#: Stop-band attenuation of the anti-alias filter, dB.
STOPBAND_DB = 80.0
#: Pass-band edge and stop-band edge as fractions of the output rate S*f_min.
PASS_FRACTION, STOP_FRACTION = 0.45, 0.5


@dataclass
class BandLimit:
    """How one source rate is brought onto the azimuth grid.

    Attributes
    ----------
    source_rate_hz : float
        The channel's sample rate.
    taps : ndarray or None
        Anti-alias FIR taps (odd length), or None when no filter is needed.
    cutoff_hz : float or None
        The filter's pass-band edge.
    highest_harmonic : int
        The highest n/rev to trust at the fastest revolution.
    below_output_rate : bool
        The source rate is below ``S * f_max``: the output is interpolated, not measured,
        above ``highest_harmonic``.
    """

    source_rate_hz: float
    taps: np.ndarray | None
    cutoff_hz: float | None
    highest_harmonic: int
    below_output_rate: bool

    @property
    def half(self) -> int:
        """Half the filter length in samples (0 without a filter)."""
        return 0 if self.taps is None else len(self.taps) // 2

    def to_json(self) -> dict:
        """The header's record of it."""
        return {"source_rate_hz": self.source_rate_hz,
                "anti_alias_cutoff_hz": self.cutoff_hz,
                "anti_alias_taps": None if self.taps is None else len(self.taps),
                "highest_harmonic": self.highest_harmonic,
                "below_output_rate": self.below_output_rate}


def band_limit(source_rate_hz: float, samples_per_rev: int, f_min_hz: float,
               f_max_hz: float) -> BandLimit:
    """Design the band-limit handling for one source rate.

    Parameters
    ----------
    source_rate_hz : float
        Hz.
    samples_per_rev : int
        S.
    f_min_hz, f_max_hz : float
        Slowest and fastest rotor speed among the revolutions imported, Hz.
    """
    from scipy.signal import firwin, kaiserord

    fs = float(source_rate_hz)
    S = int(samples_per_rev)
    nyq_out = 0.5 * S * f_min_hz
    below = fs < S * f_max_hz
    if 0.5 * fs <= nyq_out:
        top = int(np.floor(PASS_FRACTION * fs / f_max_hz))
        return BandLimit(fs, None, None, max(0, min(top, S // 2 - 1)), below)
    fp, fstop = PASS_FRACTION * S * f_min_hz, STOP_FRACTION * S * f_min_hz
    numtaps, beta = kaiserord(STOPBAND_DB, (fstop - fp) / (0.5 * fs))
    numtaps |= 1  # odd: a whole-sample delay, removed by centring
    taps = firwin(numtaps, 0.5 * (fp + fstop), window=("kaiser", beta), fs=fs)
    top = int(np.floor(fp / f_max_hz))
    return BandLimit(fs, taps, fp, max(0, min(top, S // 2 - 1)), below)


def resample_channel(source, ch, t_query: np.ndarray, bl: BandLimit,
                     full_scale: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Values of ``ch`` at the increasing times ``t_query`` (s), band-limited.

    Parameters
    ----------
    source : TimeSource
        The file.
    ch : SourceChannel
        The channel.
    t_query : ndarray
        Increasing times within the channel's time span.
    bl : BandLimit
        From :func:`band_limit` for the channel's rate.
    full_scale : (float, float), optional
        The channel's ADC range in its own unit; samples at or beyond it are over-range.

    Returns
    -------
    values : ndarray
        Same shape as ``t_query``, the channel's unit.
    overrange : ndarray of bool or None
        Where an over-range source sample contributes to the output (None without a full
        scale).
    """
    tb = ch.timebase
    n = source.timebases[tb].n
    i_lo = int(max(source.index_at(tb, t_query[0]), 0))
    i_hi = int(min(source.index_at(tb, t_query[-1]) + 2, n))
    h = bl.half
    a, b = max(i_lo - h, 0), min(i_hi + h, n)
    x = source.values(ch, a, b)
    if np.isnan(x).any():
        bad = int(np.flatnonzero(np.isnan(x))[0]) + a
        from hhcctl.errors import InputError
        raise InputError(f"channel {ch.name} has a NaN sample at index {bad}", source.path)
    over_src = None
    if full_scale is not None:
        over_src = (x <= full_scale[0]) | (x >= full_scale[1])
    if h:
        from scipy.signal import oaconvolve
        pad = (h - (i_lo - a), h - (b - i_hi))  # non-zero only at the ends of the file
        xp = np.pad(x, pad, mode="edge") if any(pad) else x
        # float32 halves the FFT work; its 6e-8 relative error is far below the int16
        # counts' resolution (1/60000 of the channel's range)
        y = oaconvolve(xp.astype(np.float32), bl.taps.astype(np.float32), mode="valid")
        y = y.astype(np.float64)
        if over_src is not None and over_src.any():
            op = np.pad(over_src.astype(np.float64), pad, mode="edge")
            over_src = np.convolve(op, np.ones(2 * h + 1), mode="valid") > 0.5
        elif over_src is not None:
            over_src = over_src[i_lo - a:i_hi - a]
    else:
        y = x[i_lo - a:i_hi - a]
        if over_src is not None:
            over_src = over_src[i_lo - a:i_hi - a]
    ts = source.times(tb, i_lo, i_hi)
    vals = np.interp(t_query, ts, y)
    over = None
    if over_src is not None:
        if over_src.any():
            idx = np.clip(np.searchsorted(ts, t_query, side="right") - 1, 0, len(ts) - 1)
            over = over_src[idx] | over_src[np.minimum(idx + 1, len(ts) - 1)]
        else:
            over = np.zeros(t_query.shape, bool)
    return vals, over
