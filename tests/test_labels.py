"""The row-label grammar (hhcctl.labels): parse, format, mean rows, cos/sin pairs."""

import pytest

from hhcctl import labels
from hhcctl.errors import InputError


@pytest.mark.parametrize("label, out", [("Z1.1c", ("Z1", 1, "c")), ("Fz.4s", ("Fz", 4, "s")),
                                        ("Fz.0", ("Fz", 0, "c")), ("a.b.2c", ("a.b", 2, "c")),
                                        ("Mx.12s", ("Mx", 12, "s"))])
def test_parse(label, out):
    p = labels.parse(label)
    assert p == out and (p.signal, p.order, p.part) == out
    assert p.is_mean == (out[1] == 0)


@pytest.mark.parametrize("label", ["Z1", "Z1.xs", "Z1.0s", "Z1.-1c", ".1c", "Z1.", "Z1.c",
                                   "Z1.1x", "Z1. 1c", "Z1.+1c", "Z1.1_0c", "Z1.\u0661c", ""])
def test_rejects(label):
    assert labels.parse_or_none(label) is None
    with pytest.raises(InputError, match="bad coefficient label"):
        labels.parse(label)
    assert not labels.is_mean(label) and labels.order_of(label) is None


def test_non_string_is_not_a_label():
    assert labels.parse_or_none(None) is None and labels.parse_or_none(3) is None


@pytest.mark.parametrize("sig", ["Z1", "Fz", "a.b"])
@pytest.mark.parametrize("n", [0, 1, 4, 16])
@pytest.mark.parametrize("part", ["c", "s"])
def test_format_parse_round_trip(sig, n, part):
    if n == 0 and part == "s":
        return
    text = labels.format_label(sig, n, part)
    p = labels.parse(text)
    assert p == (sig, n, part) and str(p) == text
    assert labels.format_label(*p) == text


def test_mean_rows():
    assert labels.format_label("Fz", 0) == "Fz.0" and labels.format_label("Fz", 0, "c") == "Fz.0"
    assert labels.is_mean("Fz.0") and not labels.is_mean("Fz.1c")
    assert labels.is_mean("Fz.0c")      # the mean written with its part still is the mean
    assert labels.order_of("Z2.3s") == 3


def test_row_labels_order_and_round_trip():
    rows = labels.row_labels(["Z1", "Fz"], [0, 1, 2])
    assert rows == ["Z1.0", "Z1.1c", "Z1.1s", "Z1.2c", "Z1.2s",
                    "Fz.0", "Fz.1c", "Fz.1s", "Fz.2c", "Fz.2s"]
    assert [str(labels.parse(r)) for r in rows] == rows


def test_harmonic_pairs():
    rows = ["Z1.0", "Z1.1c", "Z1.1s", "Fz.2s", "Fz.2c"]
    pairs, means = labels.harmonic_pairs(rows)
    assert pairs == [(1, 2), (4, 3)] and means == [0]


@pytest.mark.parametrize("rows, fault", [(["Z1.1c"], "no sine partner"),
                                         (["Z1.1s"], "no cosine partner"),
                                         (["Z1.1c", "Z1.1s", "theta_1c"], "not a load")])
def test_harmonic_pairs_rejects(rows, fault):
    with pytest.raises(InputError, match=fault):
        labels.harmonic_pairs(rows)
