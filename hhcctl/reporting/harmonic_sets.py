"""The n/rev coefficients of one recording, read from the recording or its analysis document.

Plots and the report take their numbers from recordings (``.tdx`` / ``.mcap``, analysed
here with :func:`hhcctl.pipelines.analysis.analyze`) or from the JSON documents
``hhcctl analyze --json`` prints (``{"recordings": [...]}``) and the loop keeps under
``analysis/`` (one :meth:`AnalysisResult.to_json` document each). Both become a
:class:`HarmonicSet`: plain dicts of window-mean coefficients, the channels' azimuths and
the controls the rig applied.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from hhcctl.input_files import load_json, require_regular_file
from hhcctl.errors import FormatError, InputError
from hhcctl.formats.opening import open_recording
from hhcctl.formats.tedas import read_header
from hhcctl.pipelines.analysis import analyze

__all__ = ["HarmonicSet", "load_harmonics", "from_analysis", "from_doc", "z_signals",
           "DEFAULT_Z_AZIMUTH_DEG"]

#: Azimuths of Z1..Z4 when a recording does not say otherwise (conventions.md), deg.
DEFAULT_Z_AZIMUTH_DEG = {"Z1": 45.0, "Z2": 135.0, "Z3": 225.0, "Z4": 315.0}

_Z_NAME = re.compile(r"^Z(\d+)$")


@dataclass
class HarmonicSet:
    """Window-mean harmonic coefficients of one recording.

    Attributes
    ----------
    file : str
        The recording (or the analysis document when the recording is unknown).
    label : str
        Short name for legends (test point or file stem).
    signals : list of str
        Signals that carry coefficients, in the document's order.
    units : dict
        signal -> unit.
    coef : dict
        ``(signal, n)`` -> ``(c, s)``, window means in the signal's unit.
    se : dict
        ``(signal, n)`` -> ``(se_c, se_s)``, standard errors of those means.
    azimuth_deg : dict
        signal -> transducer azimuth (deg) where the recording gives one.
    azimuth_source : str
        ``"recording"`` or ``"conventions"`` (Z1..Z4 defaults).
    controls : dict
        The header's ``controls``.
    steady : bool or None
    """

    file: str
    label: str
    signals: list
    units: dict
    coef: dict
    se: dict = field(default_factory=dict)
    azimuth_deg: dict = field(default_factory=dict)
    azimuth_source: str = "conventions"
    controls: dict = field(default_factory=dict)
    steady: bool | None = None

    def has(self, signal: str, n: int) -> bool:
        """Whether ``signal`` was analysed at order ``n``."""
        return (signal, int(n)) in self.coef

    def cs(self, signal: str, n: int) -> tuple[float, float]:
        """Cosine and sine coefficient of ``signal`` at order ``n``.

        Raises
        ------
        InputError
            The signal or order is not in the set.
        """
        try:
            return self.coef[(signal, int(n))]
        except KeyError:
            have = sorted({k[1] for k in self.coef if k[0] == signal})
            if not have:
                raise InputError(f"no signal {signal!r} (have {', '.join(self.signals)})",
                                 self.file) from None
            raise InputError(f"{signal} was not analysed at {n}/rev (have {have})",
                             self.file) from None

    def amp(self, signal: str, n: int) -> float:
        """Amplitude ``A_n = hypot(c, s)`` (for n = 0 the absolute mean)."""
        c, s = self.cs(signal, n)
        return abs(c) if int(n) == 0 else float((c * c + s * s) ** 0.5)

    def azimuth(self, signal: str) -> float:
        """Azimuth of a transducer, deg (recording's ``azimuth_deg``, else conventions)."""
        if signal in self.azimuth_deg:
            return float(self.azimuth_deg[signal])
        if signal in DEFAULT_Z_AZIMUTH_DEG:
            return DEFAULT_Z_AZIMUTH_DEG[signal]
        raise InputError(f"no azimuth known for {signal} (the recording gives none and "
                         "conventions.md only places Z1..Z4)", self.file)


def z_signals(names) -> list[str]:
    """The vertical-force transducers ``Z<k>`` among ``names``, in numeric order."""
    zs = [n for n in names if _Z_NAME.match(n)]
    return sorted(zs, key=lambda n: int(_Z_NAME.match(n).group(1)))


def _label(file: str, test_point) -> str:
    return str(test_point) if test_point else Path(file).stem


def from_analysis(res, azimuth_deg: dict | None = None) -> HarmonicSet:
    """A :class:`HarmonicSet` from an :class:`~hhcctl.pipelines.analysis.AnalysisResult`."""
    coef, se = {}, {}
    for sig in res.signals:
        for n in res.harmonics:
            st = res.stats(sig, n)
            coef[(sig, int(n))] = (st.c, st.s)
            se[(sig, int(n))] = (st.se_c, st.se_s)
    return HarmonicSet(file=str(res.file), label=_label(res.file, res.test_point),
                       signals=list(res.signals), units=dict(res.units), coef=coef, se=se,
                       azimuth_deg=dict(azimuth_deg or {}),
                       azimuth_source="recording" if azimuth_deg else "conventions",
                       controls=dict(res.controls or {}), steady=bool(res.steady))


def _azimuths_from_header(header: dict) -> dict:
    out = {}
    for ch in header.get("channels", []) or []:
        if isinstance(ch, dict) and "name" in ch and isinstance(ch.get("azimuth_deg"), (int, float)):
            out[ch["name"]] = float(ch["azimuth_deg"])
    return out


def _recording_azimuths(path: Path) -> dict:
    """Azimuths from a recording's channel table (header only where the format allows)."""
    try:
        with os.fdopen(require_regular_file(path, "recording"), "rb") as f:
            magic = f.read(8)
        if magic == b"TEDASX01":
            return _azimuths_from_header(read_header(path))
        rec = open_recording(path)
        return {c.name: float(c.meta["azimuth_deg"]) for c in rec.channels
                if isinstance(c.meta.get("azimuth_deg"), (int, float))}
    except (OSError, InputError):
        return {}


def _find_recording(file: str, doc_path: Path | None) -> Path | None:
    """The recording an analysis document names, tried as given and beside the document."""
    if not file:
        return None
    cands = [Path(file)]
    if doc_path is not None and not Path(file).is_absolute():
        cands += [doc_path.parent / file, doc_path.parent.parent / file,
                  doc_path.parent.parent / "recordings" / Path(file).name]
    for c in cands:
        if c.is_file():
            return c
    return None


def from_doc(doc: dict, doc_path: str | Path | None = None) -> HarmonicSet:
    """A :class:`HarmonicSet` from one single-recording analysis document.

    Parameters
    ----------
    doc : dict
        One :meth:`AnalysisResult.to_json` document.
    doc_path : str or Path, optional
        Where it was read from (for messages and to find the recording's azimuths).

    Raises
    ------
    FormatError
        The document has no usable ``harmonics`` table.
    """
    where = None if doc_path is None else str(doc_path)
    harm = doc.get("harmonics") if isinstance(doc, dict) else None
    if not isinstance(harm, dict) or not harm:
        raise FormatError("not an analysis document (no 'harmonics' table)", where, "schema")
    coef, se = {}, {}
    try:
        for sig, by_n in harm.items():
            for n, st in by_n.items():
                coef[(sig, int(n))] = (float(st["c"]), float(st["s"]))
                se[(sig, int(n))] = (float(st.get("se_c", float("nan"))),
                                     float(st.get("se_s", float("nan"))))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise FormatError(f"malformed 'harmonics' table in analysis document ({exc})", where,
                          "schema") from None
    file = str(doc.get("file") or where or "")
    az = {}
    if isinstance(doc.get("channels"), list):
        az = _azimuths_from_header({"channels": doc["channels"]})
    if not az:
        rec = _find_recording(file, None if doc_path is None else Path(doc_path))
        if rec is not None:
            az = _recording_azimuths(rec)
    steady = doc.get("steady")
    return HarmonicSet(file=file, label=_label(file, doc.get("test_point")),
                       signals=list(harm), units=dict(doc.get("units") or {}), coef=coef,
                       se=se, azimuth_deg=az,
                       azimuth_source="recording" if az else "conventions",
                       controls=dict(doc.get("controls") or {}),
                       steady=None if steady is None else bool(steady))


def _is_json(path: Path) -> bool:
    if path.suffix.lower() == ".json":
        return True
    # A FIFO or device is refused here, before anything reads from it.
    with os.fdopen(require_regular_file(path, "input"), "rb") as f:
        head = f.read(64).lstrip()
    return head[:1] in (b"{", b"[")


def load_harmonics(path, harmonics=(1,), signals=None, hub: bool = False) -> list[HarmonicSet]:
    """Harmonic sets from a recording or an analysis JSON file.

    Parameters
    ----------
    path : str or Path
        A ``.tdx`` / ``.mcap`` recording (analysed here), an ``hhcctl analyze --json``
        document (one set per recording in it) or a single-recording document.
    harmonics : sequence of int
        Orders to analyse when ``path`` is a recording.
    signals : list of str, optional
        Signals to analyse when ``path`` is a recording (every channel by default).
    hub : bool
        Add the hub loads when ``path`` is a recording.

    Returns
    -------
    list of HarmonicSet

    Raises
    ------
    InputError, FormatError
        Missing or unreadable file, not a recording or analysis document.
    """
    p = Path(path)
    if not p.exists():
        raise InputError("no such file", str(p))
    if p.is_dir():
        raise InputError("is a directory, not a recording or analysis document", str(p))
    if _is_json(p):
        doc, _ = load_json(p, error=FormatError)
        if isinstance(doc, dict) and isinstance(doc.get("recordings"), list):
            if not doc["recordings"]:
                raise InputError("the analysis document holds no recording", str(p))
            return [from_doc(d, p) for d in doc["recordings"]]
        return [from_doc(doc, p)]
    res = analyze(p, harmonics=list(harmonics), signals=signals, hub=hub, interference=False)
    return [from_analysis(res, _recording_azimuths(p))]
