"""Make the shipped sample recording(s) with the library.

Run from the repository root: ``python sample_data/make_sample_data.py``. The output is
bit-for-bit reproducible (fixed scenario seeds).
"""

from __future__ import annotations

from pathlib import Path

from hhcctl.hil.simulate import simulate

HERE = Path(__file__).resolve().parent

#: (file name, scenario, keyword arguments of simulate)
SAMPLES = [
    ("paper-hover-tracking.tdx", "paper-hover-tracking", {"revs": 16}),
]


def main() -> None:
    for name, scenario, kwargs in SAMPLES:
        res = simulate(scenario, path=HERE / name, **kwargs)
        print(res.summary())


if __name__ == "__main__":
    main()
