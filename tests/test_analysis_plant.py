"""Analysis on the plant's recordings: mains pickup found, recirculation not mistaken for it."""

import dataclasses

import pytest

from hhcctl.formats.tedas import write_tdx
from hhcctl.hil.plant import RotorPlant, load_scenario
from hhcctl.hil.simulate import simulate
from hhcctl.pipelines.analysis import analyze


def _record(tmp_path, scenario, revs=64, seed=1, **disturbances):
    sc = load_scenario(scenario)
    d = sc.disturbances
    d = dataclasses.replace(d, **{k: v(d) for k, v in disturbances.items()})
    plant = RotorPlant(dataclasses.replace(sc, disturbances=d), seed=seed)
    plant.settle()
    rv = plant.run(revs)
    return write_tdx(tmp_path / "r.tdx", plant.header(), rv.counts, rev_index=rv.rev_index,
                     t_pulse_ns=rv.t_pulse_ns, period_ns=rv.period_ns, status=rv.status)


def test_mains_pickup_found_on_every_channel_it_is_on(tmp_path):
    quiet = lambda d: dataclasses.replace(d.recirculation, force_N=0.0, moment_Nm=0.0)  # noqa: E731
    p = _record(tmp_path, "paper-hover-hhc", recirculation=quiet)
    res = analyze(p, harmonics=[1, 3, 4])
    amp = load_scenario("paper-hover-hhc").disturbances.pickup.amplitude
    found = {t.channel: t for t in res.interference}
    assert set(found) == {c for c, a in amp.items() if a > 0}
    for ch, t in found.items():
        assert t.freq_hz == pytest.approx(50.0, abs=0.05)
        assert t.amplitude == pytest.approx(amp[ch], rel=0.03)
        assert t.error_per_rev[3] > 5 * t.error_per_rev[1]  # 2.857/rev spoils 3/rev most


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_recirculation_is_not_reported_as_a_tone(tmp_path, seed):
    rec = simulate("paper-hover-tracking", revs=64, seed=seed, path=tmp_path / "t.tdx")
    assert analyze(rec.path, harmonics=[1, 4]).interference == []
