"""The journal: an append-only file of JSON lines, one writer and one reader.

Everything that changes a rig or a run is journaled here before the next action starts
(the push journal, the loop's ``journal.jsonl``). Each event is one line, written with a
single ``write`` and fsynced before :meth:`Journal.append` returns, so a crash leaves
whole lines and at most one torn last line.

The one policy on damage, for every reader:

- a torn **last** line (no newline at its end: the process died while writing it) is
  reported (:attr:`JournalContents.torn_tail`) and skipped — the action it describes
  had not been journaled, so it did not count as done;
- a bad line **anywhere else** is an error (:class:`~hhcctl.errors.FormatError`): the
  file was edited or damaged, and nothing read from it can be trusted.

Appending to a journal with a torn last line first cuts that fragment off and journals
it as a ``torn_line_dropped`` event (its bytes quoted), so the file stays readable and
nothing is silently lost.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field

from hhcctl.atomic_files import fsync_dir, json_safe
from hhcctl.errors import FormatError
from hhcctl.input_files import loads_bounded, read_bounded

__all__ = ["Journal", "JournalContents", "read_journal", "utc_now", "MAX_JOURNAL_BYTES"]

#: A journal larger than this is not read (a run writes a few hundred lines).
MAX_JOURNAL_BYTES = 256 << 20


def utc_now() -> str:
    """The current UTC time as ``YYYY-MM-DDTHH:MM:SS.mmmZ``."""
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"


@dataclass
class JournalContents:
    """What a journal holds.

    Attributes
    ----------
    path : str
    entries : list of dict
        Every whole event, in order.
    torn_tail : bytes or None
        The torn last line that was skipped, if any.
    """

    path: str
    entries: list = field(default_factory=list)
    torn_tail: bytes | None = None

    def __iter__(self):
        return iter(self.entries)

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i):
        return self.entries[i]


def read_journal(path) -> JournalContents:
    """Read a journal (the module's damage policy applies).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    JournalContents

    Raises
    ------
    FormatError
        A line other than a torn last one is not a JSON object with an ``event``.
    """
    path = os.fspath(path)
    data = read_bounded(path, MAX_JOURNAL_BYTES, "journal")   # a regular file, bounded
    lines = data.split(b"\n")
    # split() leaves b"" after a final newline; anything else there is a torn last line
    tail = lines.pop()
    out = JournalContents(path, [], tail if tail.strip() else None)
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            entry = loads_bounded(line.decode("utf-8"))
        except (ValueError, UnicodeDecodeError):
            raise FormatError(f"journal line {i} is not JSON (the file was damaged or edited)",
                              path, fault="journal_line") from None
        if not isinstance(entry, dict) or "event" not in entry:
            raise FormatError(f"journal line {i} is not a journal event", path,
                              fault="journal_line")
        out.entries.append(entry)
    return out


class Journal:
    """An append-only journal of JSON lines, each fsynced before the call returns.

    Parameters
    ----------
    path : str or os.PathLike
    listener : callable(entry), optional
        Told of every entry once it is on disk, as :func:`read_journal` would give it
        (the live view, hhcctl.live); it must only queue and return. One that raises is
        counted (``listener_faults``).
    """

    def __init__(self, path, listener=None):
        self.path = os.fspath(path)
        self._checked = False
        self.listener = listener
        self.listener_faults = 0

    def read(self) -> JournalContents:
        """The journal's contents (empty when the file does not exist yet)."""
        if not os.path.exists(self.path):
            return JournalContents(self.path)
        return read_journal(self.path)

    def _drop_torn_tail(self, fd: int) -> bytes | None:
        size = os.fstat(fd).st_size
        if size == 0:
            return None
        # Read back only as far as the last newline: a torn line is one line long.
        step, pos, buf = 65536, size, b""
        while pos > 0:
            n = min(step, pos)
            pos -= n
            buf = os.pread(fd, n, pos) + buf
            cut = buf.rfind(b"\n")
            if cut >= 0:
                keep = pos + cut + 1
                break
        else:
            keep = 0
        if keep == size:
            return None
        torn = os.pread(fd, size - keep, keep)
        os.ftruncate(fd, keep)
        return torn

    def append(self, event: str, **fields) -> dict:
        """Append one event line (with ``time_utc``) and fsync it.

        Returns
        -------
        dict
            The entry as written.
        """
        entry = {"time_utc": utc_now(), "event": event, **fields}
        # non-finite figures as null: the reader (like every hhcctl reader) refuses NaN
        line = (json.dumps(json_safe(entry), sort_keys=True, separators=(",", ":"),
                           default=str, allow_nan=False) + "\n").encode()
        new = not os.path.exists(self.path)
        # Under the umask like every other output (a team reads the journal of a shared run).
        fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            if not self._checked and not new:
                torn = self._drop_torn_tail(fd)
                if torn is not None:
                    note = {"time_utc": utc_now(), "event": "torn_line_dropped",
                            "bytes": torn.decode("utf-8", "backslashreplace")}
                    os.write(fd, (json.dumps(note, sort_keys=True, separators=(",", ":"))
                                  + "\n").encode())
            self._checked = True
            # One write of one whole line: a killed writer leaves whole lines only.
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)
        if new:
            fsync_dir(os.path.dirname(os.path.abspath(self.path)))
        if self.listener is not None:
            try:
                # the entry as a reader of the file gets it (sorted keys, null for NaN)
                self.listener(json.loads(line))
            except Exception:  # the view must never stop the run
                self.listener_faults += 1
        return entry
