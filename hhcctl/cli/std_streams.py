"""``-`` for standard input and output, where a command reads or writes one file.

The recording readers memory-map their file and the writers rename a finished temporary
file into place (``hhcctl.atomic_files``); neither works on a pipe. So ``-`` as an input
spools standard input into a temporary file first (bounded memory: 1 MiB at a time), and
``-`` as an output lets the library write a temporary file that is then copied to
standard output. Errors name ``-`` (standard input), never the temporary file.

A binary file is never written to a terminal, and a terminal is never read as a
recording: both are refused with one line, as ``gzip`` does.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

from hhcctl.errors import HhcctlError, InputError

__all__ = ["STDIO", "input_file", "output_file", "is_stdio"]

#: The name that means standard input (as an input) or standard output (as an output).
STDIO = "-"
_CHUNK = 1 << 20


def is_stdio(name) -> bool:
    """True for ``-``."""
    return str(name) == STDIO


def _renamed(exc: HhcctlError, tmp: str, shown: str) -> HhcctlError:
    """The same error with the temporary file's name replaced by what the user gave."""
    if exc.path == tmp:
        exc.path = shown
    exc.args = tuple(a.replace(tmp, shown) if isinstance(a, str) else a for a in exc.args)
    return exc


@contextmanager
def _spool(prefix: str, name: str):
    """A temporary file's path for the block; an error the block raises names ``-``, never
    the temporary file."""
    with tempfile.TemporaryDirectory(prefix=prefix) as folder:
        path = str(Path(folder) / name)
        try:
            yield path
        except HhcctlError as exc:
            raise _renamed(exc, path, STDIO) from None


@contextmanager
def input_file(name, stdin=None):
    """A path to read ``name`` from: ``name`` itself, or standard input spooled to a file.

    Parameters
    ----------
    name : str
        A path, or ``-`` for standard input.
    stdin : binary file, optional
        Standard input (``sys.stdin.buffer`` by default).

    Yields
    ------
    str

    Raises
    ------
    InputError
        ``-`` while standard input is a terminal, or empty.
    """
    if not is_stdio(name):
        yield str(name)
        return
    src = stdin if stdin is not None else sys.stdin.buffer
    if src.isatty():
        raise InputError("standard input is a terminal: pipe a recording into it "
                         "(hhcctl convert run.tdx -o - | hhcctl analyze -)", STDIO)
    with _spool("hhcctl-stdin-", "stdin") as path:
        with open(path, "wb") as f:
            shutil.copyfileobj(src, f, _CHUNK)
            size = f.tell()
        if size == 0:
            raise InputError("standard input is empty", STDIO)
        yield path


@contextmanager
def output_file(name, stdout=None, suffix: str = ""):
    """A path to write ``name`` to: ``name`` itself, or a file copied to standard output.

    The copy happens when the block finishes without an error; nothing reaches standard
    output from a failed write.

    Parameters
    ----------
    name : str
        A path, or ``-`` for standard output.
    stdout : binary file, optional
        Standard output (``sys.stdout.buffer`` by default).
    suffix : str
        The temporary file's suffix (for writers that choose a format by it).

    Yields
    ------
    str

    Raises
    ------
    InputError
        ``-`` while standard output is a terminal.
    """
    if not is_stdio(name):
        yield str(name)
        return
    dst = stdout if stdout is not None else sys.stdout.buffer
    if dst.isatty():
        raise InputError("will not write a binary file to a terminal: redirect standard "
                         "output (-o - > file, or | another command)", STDIO)
    with _spool("hhcctl-stdout-", f"stdout{suffix}") as path:
        yield path
        with open(path, "rb") as f:
            shutil.copyfileobj(f, dst, _CHUNK)
        dst.flush()
