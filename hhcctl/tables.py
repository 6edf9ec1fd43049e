"""Results as tables: an analysis, a T matrix or a proposal as an Arrow table or a pandas
DataFrame, for a notebook.

One schema per result, owned where the result's table already lives: an analysis is
converted by :func:`hhcctl.campaign.table.recording_rows`, so a single recording's table
has exactly the columns (and types) of a campaign's Parquet table, and the two
concatenate. pyarrow and pandas are optional dependencies (``pip install
"hhcctl[campaign]"`` and pandas): they are imported when a conversion is asked for, never
by ``import hhcctl``.
"""

from __future__ import annotations

from hhcctl.atomic_files import file_sha256
from hhcctl.errors import InputError
from hhcctl.pipelines.analysis import AnalysisResult
from hhcctl.pipelines.proposal import Proposal
from hhcctl.pipelines.tmatrix import TMatrix

__all__ = ["to_arrow", "to_pandas"]


def _pyarrow():
    try:
        import pyarrow as pa
    except ImportError:  # pragma: no cover - depends on the installed extras
        raise InputError("a table needs pyarrow: pip install 'hhcctl[campaign]'") from None
    return pa


def _analysis_table(result):
    # the campaign table module imports pyarrow when it is imported (a heavy optional dep)
    from hhcctl.campaign.table import recording_rows

    file = str(result.file)
    try:
        sha = file_sha256(file)
    except OSError:  # analysed from an object, or the file has gone: no content hash
        sha = ""
    return recording_rows(result, file=file, sha256=sha)


def _tmatrix_table(tm):
    """One row per (load row, control column): T, its standard error, units."""
    pa = _pyarrow()
    se = tm.std_error
    units = (tm.units or {}).get("T", {}) if isinstance(tm.units, dict) else {}
    rows = []
    for i, r in enumerate(tm.rows):
        for j, c in enumerate(tm.columns):
            rows.append({"row": r, "column": c, "populated": bool(tm.populated[j]),
                         "T": float(tm.T[i, j]),
                         "std_error": float(se[i, j]) if se is not None and se.shape == tm.T.shape
                         else float("nan"),
                         "unit": str(units.get(r, ""))})
    schema = pa.schema([("row", pa.string()), ("column", pa.string()), ("populated", pa.bool_()),
                        ("T", pa.float64()), ("std_error", pa.float64()), ("unit", pa.string())])
    return pa.Table.from_pylist(rows, schema=schema)


def _proposal_table(p):
    """One row per control: the controls it replaces, the proposed ones, the change (deg)."""
    pa = _pyarrow()
    rows = [{"control": lab, "was_deg": float(a), "proposed_deg": float(b), "change_deg": float(b - a)}
            for lab, a, b in zip(p.labels, p.gamma_prev_deg, p.gamma_deg)]
    schema = pa.schema([("control", pa.string()), ("was_deg", pa.float64()),
                        ("proposed_deg", pa.float64()), ("change_deg", pa.float64())])
    return pa.Table.from_pylist(rows, schema=schema)


def to_arrow(result):
    """A result as a ``pyarrow.Table``.

    Parameters
    ----------
    result : AnalysisResult, TMatrix or Proposal
        - :class:`hhcctl.pipelines.analysis.AnalysisResult`: one row per signal and order,
          the campaign table's schema (:func:`hhcctl.campaign.table.rows_schema`: ``c``,
          ``s``, ``amp`` and their spreads in the signal's unit, ``n`` in 1/rev, the
          recording's identity and controls as typed columns);
        - :class:`hhcctl.pipelines.tmatrix.TMatrix`: one row per (row, column), ``T`` in
          load unit per deg and its ``std_error``;
        - :class:`hhcctl.pipelines.proposal.Proposal`: one row per control, deg.

    Returns
    -------
    pyarrow.Table

    Raises
    ------
    InputError
        Not one of those results, or pyarrow is not installed.
    """
    if isinstance(result, AnalysisResult):
        _pyarrow()
        return _analysis_table(result)
    if isinstance(result, TMatrix):
        return _tmatrix_table(result)
    if isinstance(result, Proposal):
        return _proposal_table(result)
    raise InputError(f"no table form for a {type(result).__name__} (use an analysis, a T "
                     "matrix or a proposal)")


def to_pandas(result):
    """A result as a ``pandas.DataFrame`` (the table of :func:`to_arrow`, same columns and
    types; timestamps stay timestamps).

    Parameters
    ----------
    result : AnalysisResult, TMatrix or Proposal

    Returns
    -------
    pandas.DataFrame
    """
    try:
        import pandas  # noqa: F401  (pyarrow's to_pandas needs it)
    except ImportError:  # pragma: no cover - depends on the environment
        raise InputError("a DataFrame needs pandas: pip install pandas") from None
    return to_arrow(result).to_pandas()
