"""CSV text exports as a :class:`~.sources.TimeSource`, parsed by numpy.

The layout the importer reads: one header row of ``name [unit]`` columns, then one row per
sample, comma, semicolon or tab separated; a time column in seconds (``time``, ``t``,
``time_s`` or the caller's choice), or a sample rate from the caller when there is none.

numpy parses the numbers (``np.loadtxt`` on one block of rows at a time); what is written
here is the row index: a single vectorised pass over the bytes finds where every block of
rows starts, so any block can be parsed again later without holding the file in memory.
"""

from __future__ import annotations

import io
import re

import numpy as np

from hhcctl.errors import FormatError, InputError
from hhcctl.formats.daq.sources import SourceChannel, Timebase, TimeSource, qualified_names

__all__ = ["CsvSource", "TIME_COLUMNS", "split_name_unit"]

#: Column names taken as the time column (compared without case and unit).
TIME_COLUMNS = ("time", "t", "time_s")
_NAME_UNIT = re.compile(r"^\s*(.*?)\s*(?:\[\s*(.*?)\s*\])?\s*$")
_SCAN_BYTES = 16 << 20


def split_name_unit(text: str) -> tuple[str, str]:
    """``"Z1 [N]"`` -> ``("Z1", "N")``; a column without brackets has unit ``""``."""
    m = _NAME_UNIT.match(text.strip().strip('"'))
    return m.group(1), (m.group(2) or "")


class CsvSource(TimeSource):
    """A CSV file.

    Parameters
    ----------
    path : str
        The file.
    time_column : str, optional
        Name of the time column (s); by default the first of :data:`TIME_COLUMNS`.
    sample_rate : float, optional
        Hz, when the file has no time column.

    Raises
    ------
    InputError
        No header, no time column and no rate, an unknown ``time_column``.
    FormatError
        A row that is not numbers.
    """

    format = "csv"

    def __init__(self, path: str, time_column: str | None = None,
                 sample_rate: float | None = None):
        super().__init__(path)
        # The row index is built on the block grid, so the grid is fixed before the scan.
        from hhcctl.formats.daq import sources
        self.block_samples = sources.BLOCK_SAMPLES
        with open(self.path, "rb") as f:
            head = f.readline()
            self._data_start = f.tell()
        try:
            text = head.decode("utf-8-sig").rstrip("\r\n")
        except UnicodeDecodeError:
            raise FormatError("not a CSV text file (the first line is not UTF-8)", self.path,
                              fault="csv") from None
        self._delim = max((",", ";", "\t"), key=text.count)
        cols = [split_name_unit(c) for c in text.split(self._delim)]
        if len(cols) < 2 or any(not n for n, _ in cols):
            raise FormatError("no header row of 'name [unit]' columns", self.path, fault="csv")
        names = [n for n, _ in cols]
        if time_column is not None:
            if time_column not in names:
                raise InputError(f"no time column {time_column!r} (columns: {', '.join(names)})",
                                 self.path)
            self._time_col = names.index(time_column)
        else:
            lower = [n.lower() for n in names]
            hits = [lower.index(t) for t in TIME_COLUMNS if t in lower]
            self._time_col = hits[0] if hits else None
        self._block_offsets = self._index_rows()
        n = int(self._n_rows)
        if n < 2:
            raise InputError("fewer than two data rows", self.path)
        if self._time_col is None:
            if sample_rate is None:
                raise InputError("no time column (time, t, time_s or --time-column) and no "
                                 "--sample-rate", self.path)
            self.timebases.append(Timebase(label="rows", n=n, t0=0.0, dt=1.0 / sample_rate))
        else:
            self.timebases.append(Timebase(label=f"time column {names[self._time_col]!r}", n=n))
        self._cols = [i for i in range(len(names)) if i != self._time_col]
        addr = qualified_names([("csv", names[i]) for i in self._cols])
        for a, i in zip(addr, self._cols):
            self.channels.append(SourceChannel(name=a, unit=cols[i][1], timebase=0, key=i))
        self._number(self.channels)
        self._ncols = len(names)
        self._parsed: tuple[int, np.ndarray] | None = None

    def _index_rows(self) -> np.ndarray:
        """Byte offset of the first row of every block, from one pass over the newlines."""
        B = self.block_samples
        offsets = [self._data_start]
        rows = 0
        pos = self._data_start
        last_byte = b"\n"
        with open(self.path, "rb") as f:
            f.seek(pos)
            while True:
                buf = f.read(_SCAN_BYTES)
                if not buf:
                    break
                nl = np.flatnonzero(np.frombuffer(buf, np.uint8) == 10)
                # row r (0-based from the data start) ends at newline r; block k starts
                # after the newline that ends row k*B - 1.
                first = -(-rows // B) * B  # next multiple of B at or after `rows`
                ends = np.arange(max(first, B), rows + len(nl) + 1, B) - 1 - rows
                ends = ends[(ends >= 0) & (ends < len(nl))]
                offsets.extend((pos + nl[ends] + 1).tolist())
                rows += len(nl)
                pos += len(buf)
                last_byte = buf[-1:]
        if last_byte != b"\n" and pos > self._data_start:
            rows += 1  # a last row without a newline
        offsets = [o for o in offsets if o < pos]
        self._n_rows = rows
        return np.asarray(offsets[:-(-rows // B) or 1], dtype=np.int64)

    def _block_array(self, k: int) -> np.ndarray:
        if self._parsed is not None and self._parsed[0] == k:
            return self._parsed[1]
        i0, i1 = self.block_range(0, k)
        start = int(self._block_offsets[k])
        stop = int(self._block_offsets[k + 1]) if k + 1 < len(self._block_offsets) else None
        with open(self.path, "rb") as f:
            f.seek(start)
            raw = f.read() if stop is None else f.read(stop - start)
        try:
            arr = np.loadtxt(io.StringIO(raw.decode("utf-8")), delimiter=self._delim,
                             ndmin=2, dtype=np.float64)
        except (ValueError, UnicodeDecodeError) as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise FormatError(f"rows {i0 + 2}..{i1 + 1}: not numbers ({msg})", self.path,
                              fault="csv") from None
        if arr.shape != (i1 - i0, self._ncols):
            raise FormatError(f"rows {i0 + 2}..{i1 + 1}: expected {self._ncols} columns, got "
                              f"{arr.shape[1]}", self.path, fault="csv")
        self._parsed = (k, arr)
        return arr

    def _read_values(self, ch, i0, i1):
        return self._block_array(i0 // self.block_samples)[:, ch.key]

    def _read_times(self, tb, i0, i1):
        return self._block_array(i0 // self.block_samples)[:, self._time_col]
