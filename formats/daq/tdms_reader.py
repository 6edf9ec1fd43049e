"""NI TDMS files as a :class:`~.sources.TimeSource`, read by npTDMS.

``TdmsFile.open`` reads only the metadata; samples come from
``TdmsChannel.read_data(offset, length)``, so a file larger than memory streams. A
channel's time base is its waveform properties (``wf_start_offset``, ``wf_increment``);
channels of a group with the same properties share one. Files without waveform
properties need the sample rate from the caller.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager

import numpy as np

from hhcctl.errors import FormatError, InputError
from hhcctl.formats.daq.sources import SourceChannel, Timebase, TimeSource, qualified_names, require

__all__ = ["TdmsSource"]


def _iso(value) -> str | None:
    try:
        if hasattr(value, "as_datetime64"):
            value = value.as_datetime64("ms")
        return str(np.datetime64(value, "ms")) + "Z"
    except (TypeError, ValueError):
        return None


class _Warnings(logging.Handler):
    """Collects npTDMS's warnings about the file's structure."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


@contextmanager
def _captured_nptdms_log():
    """npTDMS's warnings collected instead of printed.

    npTDMS gives each of its module loggers a console handler of its own (``nptdms.log``),
    which would print ``[nptdms.reader WARNING] ...`` lines on stderr before the one-line
    error; that handler is held above CRITICAL while npTDMS works, and the warnings are
    collected on the package's logger to be turned into the error.
    """
    from nptdms.log import log_manager

    seen = _Warnings()
    log = logging.getLogger("nptdms")
    console = log_manager.console_handler
    level = console.level
    console.setLevel(logging.CRITICAL + 1)
    log.addHandler(seen)
    try:
        yield seen
    finally:
        log.removeHandler(seen)
        console.setLevel(level)


#: Sample intervals taken from ``wf_increment``: 1 ns (1 GHz) to 1 h.
_DT_RANGE_S = (1e-9, 3600.0)
#: ``wf_start_offset`` in s, at most this far from 0 (the times stay exact to 1 us).
_T0_LIMIT_S = 1e9


def _waveform_number(props, key: str, where: str, path: str, default=None):
    """A waveform property as a finite float, or the one-line refusal naming it."""
    v = props.get(key, default)
    if v is None:
        return None
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise FormatError(f"channel {where}: {key} is {v!r}, not a number", path, fault="tdms")
    v = float(v)
    if not np.isfinite(v):
        raise FormatError(f"channel {where}: {key} is {v!r}, not finite", path, fault="tdms")
    return v


def _tdms_kind(dtype) -> str:
    """What a TDMS channel holds, from npTDMS's dtype for it."""
    try:
        k = np.dtype(dtype).kind
    except TypeError:
        return "other"
    return {"i": "numeric", "u": "numeric", "f": "numeric", "b": "numeric",
            "c": "complex", "M": "date/time", "m": "date/time", "O": "string",
            "U": "string", "S": "string"}.get(k, "other")


#: Why a channel of each non-numeric kind is not imported.
_NOT_NUMERIC = {"complex": "holds complex numbers", "date/time": "holds timestamps",
                "string": "holds text, not numbers", "other": "holds no numbers npTDMS can read"}


class TdmsSource(TimeSource):
    """A TDMS file.

    Parameters
    ----------
    path : str
        The file.
    sample_rate : float, optional
        Hz, for channels without ``wf_increment``.

    Raises
    ------
    InputError
        npTDMS is not installed, or a channel has no time base and no rate was given.
    FormatError
        npTDMS cannot read the file, it is truncated or damaged, or a waveform property
        is not a finite number in range.
    """

    format = "tdms"

    def __init__(self, path: str, sample_rate: float | None = None):
        super().__init__(path)
        nptdms = require("nptdms", self.path)
        # npTDMS reads a truncated file up to where it ends and only logs a warning; an
        # import must not silently drop the end of a recording, so the warning is an error.
        with _captured_nptdms_log() as seen:
            try:
                self._file = nptdms.TdmsFile.open(self.path)
                groups = self._file.groups()
                chans = [(g, ch) for g in groups for ch in g.channels()]
                lengths = [len(ch) for _, ch in chans]
                dtypes = [ch.dtype for _, ch in chans]
            except Exception as exc:  # npTDMS raises many types on corrupt input
                self.close()
                raise FormatError(f"npTDMS cannot read this TDMS file ({type(exc).__name__}: "
                                  f"{str(exc).splitlines()[0] if str(exc) else 'no detail'})",
                                  self.path, fault="tdms") from None
        if seen.messages:
            self.close()
            raise FormatError(f"truncated or damaged TDMS file (npTDMS: {seen.messages[0]})",
                              self.path, fault="tdms")
        try:
            self._build(chans, lengths, dtypes, sample_rate)
        except Exception:
            self.close()
            raise

    def _build(self, chans, lengths, dtypes, sample_rate) -> None:
        start = self._file.properties.get("wf_start_time")
        tbs: dict[tuple, int] = {}
        entries, found = [], []
        for (g, ch), n, dtype in zip(chans, lengths, dtypes):
            if n == 0:
                continue
            kind = _tdms_kind(dtype)
            entries.append((g.name, ch.name))
            if kind != "numeric":
                found.append((None, ch, kind))
                continue
            props = ch.properties
            where = f"{g.name}/{ch.name}"
            dt = _waveform_number(props, "wf_increment", where, self.path)
            t0 = _waveform_number(props, "wf_start_offset", where, self.path, 0.0)
            if abs(t0) > _T0_LIMIT_S:
                raise FormatError(f"channel {where}: wf_start_offset {t0:g} s is beyond "
                                  f"+-{_T0_LIMIT_S:g} s", self.path, fault="tdms")
            if start is None:
                start = props.get("wf_start_time", g.properties.get("wf_start_time"))
            if dt is None:
                if sample_rate is None:
                    raise InputError(f"channel {where} has no wf_increment; give "
                                     "the sample rate (--sample-rate HZ)", self.path)
                dt = 1.0 / sample_rate
            elif not _DT_RANGE_S[0] <= dt <= _DT_RANGE_S[1]:
                raise FormatError(f"channel {where}: wf_increment {dt:g} s is not a sample "
                                  f"interval ({_DT_RANGE_S[0]:g} to {_DT_RANGE_S[1]:g} s)",
                                  self.path, fault="tdms")
            key = (g.name, dt, t0, n)
            if key not in tbs:
                tbs[key] = len(self.timebases)
                self.timebases.append(Timebase(label=f"group {g.name} at {1 / dt:g} Hz",
                                               n=n, t0=t0, dt=dt))
            found.append((tbs[key], ch, kind))
        ordered = []
        for name, (tb, ch, kind) in zip(qualified_names(entries), found):
            c = SourceChannel(name=name, unit=str(ch.properties.get("unit_string", "")),
                              timebase=tb, key=ch, kind=kind, reason=_NOT_NUMERIC.get(kind))
            (self.others if c.reason else self.channels).append(c)
            ordered.append(c)
        self._number(ordered)
        self.start_utc = _iso(start) if start is not None else None

    def _read_values(self, ch, i0, i1):
        with _captured_nptdms_log() as seen:
            try:
                v = np.asarray(ch.key.read_data(i0, i1 - i0), dtype=np.float64)
            except Exception as exc:
                raise FormatError(f"cannot read channel {ch.name} samples {i0}..{i1} "
                                  f"({type(exc).__name__}): truncated or corrupt", self.path,
                                  fault="tdms") from None
        if seen.messages:
            raise FormatError(f"channel {ch.name} samples {i0}..{i1}: truncated or damaged "
                              f"(npTDMS: {seen.messages[0]})", self.path, fault="tdms")
        return v

    def close(self):
        super().close()
        f = getattr(self, "_file", None)
        if f is not None:
            f.close()
            self._file = None
