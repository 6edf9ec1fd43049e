"""Model error on demand: the plant's response to the controls rotated and scaled."""

import pickle

import numpy as np
import pytest
from click.testing import CliRunner

from hhcctl.cli import cli
from hhcctl.errors import InputError
from hhcctl.hil.model_error import ModelError, parse_model_error
from hhcctl.hil.plant import RotorPlant, jacobian
from hhcctl.pipelines.analysis import analyze

ROWS = [f"Z{i}.1{c}" for i in range(1, 5) for c in "cs"]


def test_apply_rotates_each_harmonic_pair_and_scales_the_mean():
    d = np.array([2.0, 1.0, 0.0, 0.0, 3.0])           # mean, 1c, 1s, 2c, 2s
    out = ModelError(90.0, 0.5).apply(d)
    np.testing.assert_allclose(out, [1.0, 0.0, 0.5, -1.5, 0.0], atol=1e-12)
    assert not ModelError().active
    with pytest.raises(InputError):
        ModelError(0.0, 0.0)
    assert parse_model_error("95,1.5") == ModelError(95.0, 1.5)
    with pytest.raises(InputError, match="PHASE,GAIN"):
        parse_model_error("95")


def test_plant_response_change_is_rotated_and_scaled_the_baseline_is_not():
    err = ModelError(100.0, 0.6)
    p0 = RotorPlant("paper-hover-tracking")
    p1 = RotorPlant("paper-hover-tracking", model_error=err)
    b0, b1 = p0.steady_harmonics(), p1.steady_harmonics()
    # The baseline is re-solved: the inflow iteration stops at a step of 1e-12 (or 1e-13)
    # on an inflow ratio of about 0.05, a relative 2e-11 of the loads; the error turns
    # that residual of hub - hub_trim and scales it, moving it by at most (1 + gain) of
    # itself. So the baseline agrees to 1e-10 of the loads' scale (1500 N: 1.5e-7 N), not
    # to a bare 1e-9 N, which the machine's rounding already exceeds (1.37e-9 measured).
    scale = max(abs(v) for v in b0.values())
    solve_tol = 3 * 2e-11 * scale  # the inflow iteration's stopping step in load units, x3
    assert max(abs(b0[k] - b1[k]) for k in b0) <= (1 + err.gain) * solve_tol
    c = p0.controls
    c["offsets_deg"] = [0.2, -0.1, 0.0, 0.1]
    a0, a1 = p0.steady_harmonics(c), p1.steady_harmonics(c)
    for lab in ("Z1.1", "Z3.1", "Fx.1"):
        z0 = complex(a0[lab + "c"] - b0[lab + "c"], -(a0[lab + "s"] - b0[lab + "s"]))
        z1 = complex(a1[lab + "c"] - b1[lab + "c"], -(a1[lab + "s"] - b1[lab + "s"]))
        ratio = z1 / z0
        assert abs(ratio) == pytest.approx(0.6, rel=1e-9)
        assert np.degrees(np.angle(ratio)) == pytest.approx(-100.0, abs=1e-7)
    # the plant's true T (its exact linearisation) carries the same error
    J1 = err.apply_to_jacobian(jacobian("paper-hover-tracking", p0.trim_controls, ROWS), ROWS)
    h = 1e-3
    for b in range(4):
        cp, cm = p1.trim_controls, p1.trim_controls
        cp["offsets_deg"][b], cm["offsets_deg"][b] = h, -h
        hp, hm = p1.steady_harmonics(cp), p1.steady_harmonics(cm)
        fd = np.array([(hp[k] - hm[k]) / (2 * h) for k in ROWS])
        np.testing.assert_allclose(fd, J1[:, b], rtol=1e-5, atol=1e-4 * np.abs(J1).max())
    # and it survives the trip to the plant's child process
    back = pickle.loads(pickle.dumps(p1))
    # (solved again in the copy: the same answer to the inflow iteration's stopping step)
    assert back.steady_harmonics(c)["Z1.1c"] == pytest.approx(a1["Z1.1c"], rel=0,
                                                              abs=(1 + err.gain) * solve_tol)


def test_simulate_options_rotate_the_recorded_response(tmp_path):
    args = ["simulate", "--scenario", "paper-hover-tracking", "--offsets", "0.2,0,-0.2,0",
            "--revs", "16", "--seed", "1"]
    r0 = CliRunner().invoke(cli, args + ["-o", str(tmp_path / "a.tdx")])
    r1 = CliRunner().invoke(cli, args + ["--response-phase-deg", "90", "--response-gain",
                                         "1", "-o", str(tmp_path / "b.tdx")])
    rb = CliRunner().invoke(cli, ["simulate", "--scenario", "paper-hover-tracking", "--revs",
                                  "16", "--seed", "1", "-o", str(tmp_path / "base.tdx")])
    assert r0.exit_code == r1.exit_code == rb.exit_code == 0, r1.output
    F = {k: analyze(tmp_path / f"{k}.tdx", harmonics=(1,)).vector(ROWS)
         for k in ("a", "b", "base")}
    d0 = (F["a"] - F["base"]).reshape(4, 2)
    d1 = (F["b"] - F["base"]).reshape(4, 2)
    # +90 deg in the c-s plane: (c, s) -> (-s, c), within the recording noise
    np.testing.assert_allclose(d1, np.stack([-d0[:, 1], d0[:, 0]], axis=1),
                               atol=0.02 * np.abs(d0).max())
    bad = CliRunner().invoke(cli, args + ["--response-gain", "0", "-o", str(tmp_path / "c.tdx")])
    assert bad.exit_code == 2 and "gain" in bad.output
    assert not (tmp_path / "c.tdx").exists()
