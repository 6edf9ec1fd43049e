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

**The hash chain.** Every line carries ``prev``, the ``chain`` value of the line before
it ("" on the first line), and ends with ``chain``, the hex SHA-256 of its own bytes up to
that field (``prev`` included). So a line edited, deleted, duplicated or moved breaks the
chain at the first line that no longer follows, and :func:`read_journal` names that line
(:class:`~hhcctl.errors.FormatError`, fault ``journal_chain``). Lines written before
chains (no ``chain`` field) are read as before, but never after a chained one. The chain
proves order and content against accidents and clumsy edits; it is not a signature (a
writer who recomputes every hash can forge it), which is why the loop also checks every
journaled file by its sha256 and the rig's own state report.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from dataclasses import dataclass, field

from hhcctl.atomic_files import fsync_dir, json_safe
from hhcctl.errors import FormatError
from hhcctl.input_files import loads_bounded, read_bounded

__all__ = ["Journal", "JournalContents", "read_journal", "utc_now", "MAX_JOURNAL_BYTES"]

#: A journal larger than this is not read (a run writes a few hundred lines).
MAX_JOURNAL_BYTES = 256 << 20

#: How a chained line ends: its own hash, the last field (see the module docstring).
_CHAIN_TAIL = re.compile(rb',"chain":"([0-9a-f]{64})"\}$')


def _chain_line(fields: dict, prev: str) -> bytes:
    """One journal line (newline included) chained to ``prev``."""
    body = json.dumps(json_safe({**fields, "prev": prev}), sort_keys=True, separators=(",", ":"),
                      default=str, allow_nan=False).encode()
    digest = hashlib.sha256(body).hexdigest()
    return body[:-1] + b',"chain":"' + digest.encode() + b'"}\n'


def _chain_of(line: bytes) -> tuple[str | None, bool]:
    """A line's ``chain`` value and whether it matches the line's bytes (None: unchained)."""
    m = _CHAIN_TAIL.search(line)
    if m is None:
        return None, False
    body = line[:m.start()] + b"}"
    return m.group(1).decode(), hashlib.sha256(body).hexdigest() == m.group(1).decode()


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
    chained : bool
        Every line carries the hash chain from the first one (see the module docstring).
    """

    path: str
    entries: list = field(default_factory=list)
    torn_tail: bytes | None = None
    chained: bool = False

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
        A line other than a torn last one is not a JSON object with an ``event``, or the
        hash chain breaks (fault ``journal_chain``, naming the first line that does not
        follow: edited, or a line before it deleted, duplicated or moved).
    """
    path = os.fspath(path)
    data = read_bounded(path, MAX_JOURNAL_BYTES, "journal")   # a regular file, bounded
    lines = data.split(b"\n")
    # split() leaves b"" after a final newline; anything else there is a torn last line
    tail = lines.pop()
    out = JournalContents(path, [], tail if tail.strip() else None)
    prev = None          # the previous line's chain value, once the chain has begun
    before = ""          # what a first chained line must name: "" or a plain line's hash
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
        chain, intact = _chain_of(line)
        if chain is None:
            if prev is not None:
                raise FormatError(f"journal line {i} carries no hash chain after chained lines "
                                  "(the file was edited)", path, fault="journal_chain")
            before = hashlib.sha256(line).hexdigest()     # a line from before chains
            out.entries.append(entry)
            continue
        if not intact:
            raise FormatError(f"journal line {i} does not match its own hash (the line was "
                              "edited)", path, fault="journal_chain")
        if entry.get("prev") != (before if prev is None else prev):
            raise FormatError(f"journal line {i} does not follow the line before it in the hash "
                              "chain (a line was deleted, duplicated or moved)", path,
                              fault="journal_chain")
        prev = chain
        out.entries.append(entry)
    out.chained = prev is not None and before == ""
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
        self._prev = ""      # the chain value of the last line written or found
        self.listener = listener
        self.listener_faults = 0

    def read(self) -> JournalContents:
        """The journal's contents (empty when the file does not exist yet)."""
        if not os.path.exists(self.path):
            return JournalContents(self.path)
        return read_journal(self.path)

    def _drop_torn_tail(self, fd: int) -> bytes | None:
        """Cut a torn last line off; learn the last whole line's chain value."""
        size = os.fstat(fd).st_size
        if size == 0:
            return None
        # Read back only as far as the newline before the last whole line: a torn line is
        # one line long, and the last whole line gives the chain to continue.
        step, pos, buf = 65536, size, b""
        while pos > 0 and buf.count(b"\n") < 2:
            n = min(step, pos)
            pos -= n
            buf = os.pread(fd, n, pos) + buf
        last = buf.rfind(b"\n")
        keep = pos + last + 1 if last >= 0 else 0
        if last >= 0:
            self._learn_prev(buf[buf.rfind(b"\n", 0, last) + 1:last])
        if keep == size:
            return None
        torn = os.pread(fd, size - keep, keep)
        os.ftruncate(fd, keep)
        return torn

    def _learn_prev(self, line: bytes) -> None:
        """Continue the chain after ``line`` (a line written before chains: its hash)."""
        if not line.strip():
            return
        chain, _ = _chain_of(line)
        self._prev = chain if chain is not None else hashlib.sha256(line).hexdigest()

    def append(self, event: str, **fields) -> dict:
        """Append one event line (with ``time_utc``) and fsync it.

        Returns
        -------
        dict
            The entry as written.
        """
        entry = {"time_utc": utc_now(), "event": event, **fields}
        new = not os.path.exists(self.path)
        # Under the umask like every other output (a team reads the journal of a shared run).
        fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            if not self._checked and not new:
                torn = self._drop_torn_tail(fd)
                if torn is not None:
                    note = _chain_line({"time_utc": utc_now(), "event": "torn_line_dropped",
                                        "bytes": torn.decode("utf-8", "backslashreplace")},
                                       self._prev)
                    os.write(fd, note)
                    self._prev, _ = _chain_of(note[:-1])
            self._checked = True
            # non-finite figures as null: the reader (like every hhcctl reader) refuses NaN
            line = _chain_line(entry, self._prev)
            # One write of one whole line: a killed writer leaves whole lines only.
            os.write(fd, line)
            os.fsync(fd)
            self._prev, _ = _chain_of(line[:-1])
        finally:
            os.close(fd)
        if new:
            fsync_dir(os.path.dirname(os.path.abspath(self.path)))
        written = json.loads(line)   # as a reader will read it back
        if self.listener is not None:
            try:
                self.listener(json.loads(line))  # its own copy
            except Exception:  # the view must never stop the run
                self.listener_faults += 1
        return written
