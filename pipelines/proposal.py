"""The controller's proposal: the result object and its file (docs/controller.md).

The rig client reads this file, checks its integrity and applies
:meth:`Proposal.controls_dict` after the operator approved it. The integrity field is
the hex SHA-256 of the canonical JSON of everything else:
``json.dumps(doc_without_integrity, sort_keys=True, separators=(",", ":")).encode()``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hhcctl.errors import FormatError
from hhcctl.pipelines.excitation import controls_fragment
from hhcctl.pipelines.tmatrix import write_json_atomic

__all__ = ["Proposal", "FORMAT", "VERSION", "canonical_sha256"]

FORMAT = "hhcctl-proposal"
VERSION = 1
_KEYS = ("mode", "gamma_deg", "gamma_prev_deg", "labels", "limits", "thrust", "predicted",
         "active_constraints", "solver", "tmatrix", "recording", "created_utc")


def canonical_sha256(doc: dict) -> str:
    """Hex SHA-256 of the canonical JSON of ``doc`` without its ``integrity`` key."""
    body = {k: v for k, v in doc.items() if k != "integrity"}
    return hashlib.sha256(json.dumps(body, sort_keys=True,
                                     separators=(",", ":")).encode()).hexdigest()


@dataclass
class Proposal:
    """A verified controller proposal.

    Attributes
    ----------
    mode : str
        ``"tracking"`` or ``"hhc"``.
    gamma_deg, gamma_prev_deg : list of float
        Proposed and current controls, deg, conventions order.
    labels : list of str
    limits : dict
        ``{"delta_deg", "constraint", "max_step_deg"}``.
    thrust : dict
        ``{"policy", "compensation", "predicted_change_N"}``.
    predicted : dict
        ``{"coefficients": {label: value}, "amplitudes": {signal: value},
        "reduction_pct": float, "amplitudes_current": {signal: value}}``.
    active_constraints : list of str
    solver : dict
        ``{"name", "iterations", "status", "solve_time_s"}`` (plus ``verification``).
    tmatrix, recording : dict
        ``{"path", "sha256"}``.
    created_utc : str
    """

    mode: str
    gamma_deg: list
    gamma_prev_deg: list
    labels: list
    limits: dict
    thrust: dict
    predicted: dict
    active_constraints: list
    solver: dict
    tmatrix: dict
    recording: dict
    created_utc: str
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        """The proposal document with its integrity hash."""
        doc = {"format": FORMAT, "version": VERSION}
        for k in _KEYS:
            doc[k] = getattr(self, k)
        doc.update(self.extra)
        doc = json.loads(json.dumps(doc, allow_nan=False))    # plain JSON types only
        doc["integrity"] = {"sha256": canonical_sha256(doc)}
        return doc

    def write(self, path: str | Path) -> str:
        """Write atomically; return the file's SHA-256."""
        return write_json_atomic(path, self.to_json())

    def controls_dict(self) -> dict:
        """The header-``controls`` fragment the rig is asked to apply.

        ``{"offsets_deg": [...], "thrust_compensation": bool}`` in tracking mode,
        ``{"hhc_deg": {"2": [c, s], ..., "5": [c, s]}, "thrust_compensation": bool}`` in
        HHC mode.
        """
        return controls_fragment(self.mode, np.asarray(self.gamma_deg, float),
                                 bool(self.thrust.get("compensation", False)))

    @classmethod
    def from_json(cls, doc: dict, path: str | None = None) -> "Proposal":
        """Build from a document, verifying format, version and integrity."""
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise FormatError(f"not a proposal file (format must be {FORMAT!r})", path,
                              "format")
        if doc.get("version") != VERSION:
            raise FormatError(f"unsupported proposal version {doc.get('version')!r}", path,
                              "version")
        integ = doc.get("integrity")
        if not isinstance(integ, dict) or not isinstance(integ.get("sha256"), str):
            raise FormatError("proposal has no integrity hash", path, "integrity")
        if integ["sha256"] != canonical_sha256(doc):
            raise FormatError("proposal integrity check failed (the file was changed after "
                              "it was written)", path, "integrity")
        missing = [k for k in _KEYS if k not in doc]
        if missing:
            raise FormatError(f"proposal lacks {', '.join(missing)}", path, "schema")
        if doc["mode"] not in ("tracking", "hhc") or \
                len(doc["gamma_deg"]) != len(doc["labels"]):
            raise FormatError("proposal mode or gamma_deg/labels are malformed", path, "schema")
        extra = {k: v for k, v in doc.items()
                 if k not in _KEYS and k not in ("format", "version", "integrity")}
        return cls(**{k: doc[k] for k in _KEYS}, extra=extra)

    @classmethod
    def load(cls, path: str | Path) -> "Proposal":
        """Read a proposal file and verify its integrity.

        Raises
        ------
        FormatError
            Not JSON, not a proposal, or the integrity hash does not match.
        """
        try:
            doc = json.loads(Path(path).read_bytes())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FormatError(f"not JSON: {exc}", str(path), "json") from exc
        return cls.from_json(doc, str(path))
