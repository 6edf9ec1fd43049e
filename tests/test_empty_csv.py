"""A CSV holding only a byte-order mark or only comments (issue 26): every command refuses
it in one line that says it is an empty CSV, not "wrong magic" or an unknown format."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from hhcctl.cli import cli


@pytest.mark.parametrize("content", [b"\xef\xbb\xbf", b"# DIAdem export\r\n# Lauf 14\r\n",
                                     b"\xef\xbb\xbf# only a comment\n\n"])
@pytest.mark.parametrize("command", [["inspect"], ["analyze"], ["import", "--tacho", "t"]])
def test_an_empty_csv_is_refused_as_one(tmp_path, content, command):
    src = tmp_path / "empty.csv"
    src.write_bytes(content)
    out = tmp_path / "o.tdx"
    args = [command[0], str(src), *command[1:]] + (["-o", str(out)] if command[0] == "import" else [])
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert lines == [f"hhcctl: error: {src}: an empty CSV: only a byte-order mark, comments "
                     "or blank lines, no header and no data"], r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.csv"]


def test_comments_longer_than_the_sniffed_head_are_not_called_empty(tmp_path):
    # only the first 4 KiB are sniffed: the header may come after them
    from hhcctl.formats.opening import sniff_format
    src = tmp_path / "long.csv"
    src.write_text("# comment\n" * 500 + "time [s],ai0 [V]\n0,1\n")
    sniff_format(src)  # raises FormatError "an empty CSV" if the guard looks at the head only
