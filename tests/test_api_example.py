"""The public Python API: the worked example of docs/api.md runs as written, the names
load lazily, results convert to Arrow and pandas with the campaign table's schema, and
the API reference builds offline."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import hhcctl

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data" / "paper-hover-tracking.tdx"


def api_example() -> str:
    text = (ROOT / "docs" / "api.md").read_text()
    m = re.search(r"^## A worked example.*?^```python\n(.*?)^```", text, re.S | re.M)
    assert m, "docs/api.md has no ```python block under 'A worked example'"
    return m.group(1)


def test_docs_api_example_runs_as_written(tmp_path):
    script = tmp_path / "example.py"
    script.write_text(api_example())
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                       text=True, timeout=600, env={k: v for k, v in os.environ.items()
                                                    if not k.startswith("HHCCTL_")})
    assert r.returncode == 0, f"stdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"
    out = r.stdout
    assert re.search(r"Z1 1/rev \d+\.\d N, steady: (True|False)", out)
    assert "predicted reduction" in out and "dtheta_01" in out
    assert sorted(p.name for p in tmp_path.glob("*.tdx")) == ["base.tdx"] + [f"id{k}.tdx" for k in range(1, 7)]


def test_import_is_lazy_and_every_name_resolves():
    code = ("import sys, hhcctl; heavy = [m for m in ('numpy', 'scipy', 'matplotlib', 'pyarrow')"
            " if m in sys.modules]; print(heavy)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
    for name in hhcctl.__all__:
        assert getattr(hhcctl, name) is not None, name
    assert hhcctl.analyze is __import__("hhcctl.pipelines.analysis", fromlist=["analyze"]).analyze
    with pytest.raises(AttributeError):
        hhcctl.no_such_thing  # noqa: B018


def test_analysis_table_has_the_campaign_schema():
    pa = pytest.importorskip("pyarrow")
    pytest.importorskip("pandas")
    from hhcctl.campaign.table import rows_schema

    res = hhcctl.analyze(str(SAMPLE), harmonics=[0, 1], signals=["Z1", "Z2"])
    t = hhcctl.to_arrow(res)
    assert t.schema.equals(rows_schema())
    assert t.num_rows == 4
    df = hhcctl.to_pandas(res)
    row = df[(df.signal == "Z1") & (df.n == 1)].iloc[0]
    st = res.stats("Z1", 1)
    assert (row.c, row.s, row.amp) == (st.c, st.s, st.amp)   # the same numbers, not rounded
    assert isinstance(t, pa.Table)
    with pytest.raises(hhcctl.InputError, match="no table form"):
        hhcctl.to_arrow(object())


@pytest.mark.skipif(subprocess.run([sys.executable, "-c", "import pdoc"],
                                   capture_output=True).returncode != 0,
                    reason="pdoc is not installed (pip install -e '.[docs]')")
def test_api_reference_builds_offline(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pdoc", "--docformat", "numpy", "--no-show-source",
                        "-o", str(tmp_path), "hhcctl", "hhcctl.tables"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    page = (tmp_path / "hhcctl" / "tables.html").read_text()
    assert "to_pandas" in page and "Parameters" in page
