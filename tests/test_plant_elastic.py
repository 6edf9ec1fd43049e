"""Known answers of the elastic plant (issue 16): rotating beams, Wagner, hover momentum
theory, periodic-solution convergence, second-order hub loads, S4 vibration and its
nonlinearity."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hhcctl.hil.blade_modes import BeamProperties, fan_diagram, rotating_modes
from hhcctl.hil.controls import n_applied
from hhcctl.hil.elastic_rotor import ElasticRotorModel
from hhcctl.hil.inflow import gain_matrix
from hhcctl.hil.plant import RotorPlant, jacobian
from hhcctl.hil.rotor import Dissimilarity, FlightCondition, RotorParameters
from hhcctl.hil.scenarios import load_scenario
from hhcctl.hil.unsteady_aero import KUSSNER, WAGNER, theodorsen
from hhcctl.hil.wake import segment_normal_velocity

# Uniform cantilever, nondimensional omega / sqrt(EI / (m L^4)) at rotor speeds
# Omega / sqrt(EI / (m L^4)) (Hodges and Rutkowski, AIAA J. 19(11), 1981, Table 1;
# the same values in Wright et al., J. Sound Vib. 1982). Southwell: omega^2 = omega_0^2 + K Omega^2.
ROTATING_BEAM = {0.0: (3.5160, 22.0345), 1.0: (3.6817, 22.1810), 2.0: (4.1373, 22.6149),
                 5.0: (6.4495, 25.4461), 12.0: (13.1702, None)}


@pytest.mark.parametrize("speed", sorted(ROTATING_BEAM))
def test_rotating_uniform_beam_matches_published_frequencies(speed):
    beam = BeamProperties(root_m=0.0, tip_m=1.0, mass_per_length=1.0, ei_flap=1.0, ei_lag=1.0,
                          gj=1.0, torsion_inertia=1.0, n_elements=20)
    m = rotating_modes(beam, speed, n_flap=2)
    w = m.flap_hz * 2 * np.pi
    first, second = ROTATING_BEAM[speed]
    assert w[0] == pytest.approx(first, rel=2e-4)
    if second:
        assert w[1] == pytest.approx(second, rel=5e-4)
    # Southwell coefficient of the first mode at Omega = 1: 1.193 (the textbook value).
    if speed == 1.0:
        assert (w[0] ** 2 - 3.5160 ** 2) == pytest.approx(1.193, abs=0.003)


def test_lag_and_torsion_rotating_relations():
    # Lag: omega_lag^2 = omega_flap^2 - Omega^2 for equal stiffness (the in-plane
    # centrifugal term); torsion of a uniform clamped-free bar: (pi/2)^2 GJ/(I L^2) + Omega^2.
    beam = BeamProperties(root_m=0.0, tip_m=1.0, mass_per_length=1.0, ei_flap=1.0, ei_lag=1.0,
                          gj=2.0, torsion_inertia=0.5, n_elements=40)
    m = rotating_modes(beam, 3.0)
    assert (m.lag_hz[0] * 2 * np.pi) ** 2 == pytest.approx((m.flap_hz[0] * 2 * np.pi) ** 2 - 9.0, rel=1e-7)
    assert (m.torsion_hz[0] * 2 * np.pi) ** 2 == pytest.approx((np.pi / 2) ** 2 * 4.0 + 9.0, rel=2e-3)


def test_fan_diagram_of_the_model_blade():
    rp = RotorParameters()
    beam = BeamProperties(rp.beam_root * rp.radius_m, rp.radius_m, rp.mass_per_length,
                          rp.ei_flap, rp.ei_lag, rp.gj, rp.torsion_inertia)
    fan = fan_diagram(beam, rp.nominal_hz, n_speeds=7)
    assert fan.labels == ["1F", "2F", "1L", "1T"]
    nom = fan.nominal_per_rev
    assert nom["1F"] == pytest.approx(1.12, abs=0.01)      # hingeless, about 1.1/rev
    assert nom["1L"] == pytest.approx(0.78, abs=0.01)      # soft in-plane: below 1/rev
    assert nom["1T"] == pytest.approx(3.8, abs=0.05)
    assert 2.6 < nom["2F"] < 3.4
    assert np.all(np.diff(fan.frequency_hz, axis=0) > 0)  # every mode stiffens with speed


def test_wagner_state_space_reproduces_the_indicial_function_and_theodorsen():
    s, we = WAGNER.step_response(60.0, 600)
    np.testing.assert_allclose(we, WAGNER.indicial(s), atol=1e-12)
    assert WAGNER.indicial(0.0) == pytest.approx(0.5) and WAGNER.indicial(1e4) == pytest.approx(1.0)
    assert KUSSNER.indicial(0.0) == pytest.approx(0.0)
    # Independent check: Jones' approximation against Theodorsen's C(k) (Hankel functions).
    k = np.array([0.02, 0.05, 0.1, 0.2, 0.5, 1.0])
    assert np.max(np.abs(WAGNER.frequency_response(k) - theodorsen(k))) < 0.02


def test_periodic_operator_matches_time_marching_with_varying_speed():
    # The collocation operator against a time-marched state-space until periodic, for a
    # section whose speed varies around the azimuth as on an advancing/retreating blade.
    from hhcctl.hil.rotor import _fourier_derivatives

    n = 64
    d1, _ = _fourier_derivatives(n)
    psi = 2 * np.pi * np.arange(n) / n
    rate = 2 * 2.0 * (0.6 + 0.318 * np.sin(psi)) / 0.121
    w = np.cos(3 * psi) + 0.4 * np.sin(psi)
    op = WAGNER.periodic_operator(d1, rate)
    sub = 400
    fine = np.linspace(0, 2 * np.pi, n * sub, endpoint=False)
    rf = 2 * 2.0 * (0.6 + 0.318 * np.sin(fine)) / 0.121
    wf = np.cos(3 * fine) + 0.4 * np.sin(fine)
    dt = fine[1]
    y = np.zeros(2)
    a, b = np.array(WAGNER.a), np.array(WAGNER.b)
    for _ in range(6):                               # revolutions until periodic
        out = np.empty(fine.size)
        for i in range(fine.size):
            out[i] = (1 - a.sum()) * wf[i] + np.sum(a * b * y)
            y = y + dt * rf[i] * (-b * y + wf[i])
    np.testing.assert_allclose(op @ w, out[::sub], atol=0.01)


def _hover_model(theta, **kw):
    rp = dataclasses.replace(RotorParameters(), model="elastic", **kw)
    return ElasticRotorModel(rp, FlightCondition(), Dissimilarity()), rp


@pytest.mark.parametrize("physics", [{}, {"compressibility": True, "noncirculatory": True}])
def test_hover_thrust_and_power_match_momentum_theory(physics):
    # Also with the compressible lift slope and the apparent-mass loads (the scenarios'
    # physics): momentum theory and the profile power hold whatever the section's slope.
    for theta in (4.0, 8.0):
        model, rp = _hover_model(theta, **physics)
        u = np.zeros(n_applied(4))
        u[0] = theta
        hub, state = model.steady_hub(u)
        t = hub[2].mean()
        lam = state[0]
        # Momentum theory: uniform inflow lambda = sqrt(C_T / 2) (Pitt-Peters in hover).
        ct = t / (rp.air_density * model.disc_area * model.tip_speed ** 2)
        assert lam == pytest.approx(math.sqrt(ct / 2), rel=1e-9)
        # Power = ideal induced power + blade-element profile power (uniform inflow).
        p_ideal = t ** 1.5 / math.sqrt(2 * rp.air_density * model.disc_area)
        sigma = rp.solidity
        x0, b = rp.root_cutout, rp.tip_loss
        p_prof = (rp.air_density * model.disc_area * model.tip_speed ** 3 * sigma * rp.cd0 / 8
                  * (b ** 4 - x0 ** 4))
        power = -hub[5].mean() * rp.omega
        assert power == pytest.approx(p_ideal + p_prof, rel=0.01)
        assert t > 500


def test_periodic_solution_converges_with_the_azimuth_grid():
    sc = load_scenario("hart2-forward-flight")
    rp = dataclasses.replace(sc.rotor, wake="none")
    u = np.zeros(n_applied(4))
    u[:3] = (10.0, 3.0, -4.0)
    u[3 + 4 + 4] = 0.5                                   # 4c HHC
    res = []
    for n in (32, 64, 128):
        m = ElasticRotorModel(rp, sc.condition, sc.dissimilarity, n_psi=n)
        hub, _ = m.steady_hub(u)
        f = np.fft.rfft(hub[2]) / n * 2
        res.append((hub[2].mean(), abs(f[4])))
    # 64 points agree with 128 to 0.1 % (mean) and 2 % (4/rev); 32 is coarser.
    assert res[1][0] == pytest.approx(res[2][0], rel=1e-3)
    assert res[1][1] == pytest.approx(res[2][1], rel=0.02)
    assert res[1][1] > 1.0


def test_second_order_radial_terms_are_all_kept():
    # With identical blades and the lift switched off by zero density, the radial root
    # force is the centrifugal force of the deflected blade: m Omega^2 (r + u_r) - m u_r''.
    # Coning under a static flap deflection shortens the blade: check against the
    # modal foreshortening integral computed independently on a fine grid.
    sc = load_scenario("ideal-hover")
    rp = dataclasses.replace(sc.rotor, model="elastic")
    m = ElasticRotorModel(rp, sc.condition, sc.dissimilarity)
    u = np.zeros(n_applied(4))
    u[0] = 6.0
    state = m.solve_inflow(u)
    bl = m.blade_loads(u, state)
    b0 = m.blades[0]
    tip = bl["tip_flap"][0].mean()
    assert tip > 0.01                                    # coned up by a centimetre or more
    rs = np.linspace(rp.beam_root * rp.radius_m, rp.radius_m, 4001)
    # Static deflection shape: recover the modal amplitudes from the solve.
    theta = m.blade_pitch(u)[0]
    q = m._solve_blade(b0, theta, m.inflow(state))[0]
    _, slope = b0.modes.flap(rs)
    wp = q[:m.nf, 0] @ slope
    ur = -0.5 * np.concatenate([[0], np.cumsum(0.5 * (wp[1:] ** 2 + wp[:-1] ** 2) * np.diff(rs))])
    cf_short = (rp.omega ** 2 * np.trapezoid(b0.m * ur, rs))
    cf_full = rp.omega ** 2 * b0.int_mr
    lift_tilt = bl["radial"][0].mean() - cf_full - cf_short
    assert cf_short < 0 and abs(cf_short) > 1.0          # newtons: not negligible
    # What is left is the lift tilt -int L w' dr (negative: the lift leans inward).
    assert lift_tilt < 0


def test_s4_vibration_level_and_nonlinear_response():
    p = RotorPlant("hart2-forward-flight")
    h = p.steady_harmonics()
    fz4 = math.hypot(h["Fz.4c"], h["Fz.4s"])
    assert h["Fz.0"] > 4000
    assert fz4 > 0.003 * h["Fz.0"]                       # see docs/plant.md for the level
    out = ["Fz.4c", "Fz.4s", "Mx.4c", "Mx.4s", "My.4c", "My.4s"]
    t0 = jacobian("hart2-forward-flight", p.controls, out, mode="hhc")
    c = p.controls
    # 2 deg of 4/rev with 3/rev and 5/rev: the miss-distance term moves T by about 6 %.
    c["hhc_deg"] = {"2": [0.0, 0.0], "3": [1.5, -1.0], "4": [2.0, 0.8], "5": [-1.2, 1.2]}
    t1 = jacobian("hart2-forward-flight", c, out, mode="hhc")
    change = np.linalg.norm(t1 - t0) / np.linalg.norm(t0)
    assert change > 0.03, change                          # measurably nonlinear


def test_blade_dissimilarities_make_the_1rev_depend_on_thrust():
    # Pitch alone cannot track a rotor whose blades differ in stiffness, mass and c.g.:
    # offsets that null the Z 1/rev at one thrust leave a residual at another.
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from plant_helpers import Z_LABELS, z_amplitudes, z_vector

    sc = load_scenario("paper-hover-tracking")
    p = RotorPlant(sc)
    t = jacobian(sc, p.controls, Z_LABELS)
    a = np.vstack([t, 100.0 * np.ones(4)])
    x = np.linalg.lstsq(a, np.concatenate([-z_vector(p.steady_harmonics()), [0.0]]), rcond=1e-9)[0]
    c = p.controls
    c["offsets_deg"] = list(x)
    tracked = z_amplitudes(z_vector(p.steady_harmonics(c))).mean()
    c2 = dict(c)
    c2["theta0_deg"] = c["theta0_deg"] + 1.5
    off_thrust = z_amplitudes(z_vector(p.steady_harmonics(c2))).mean()
    assert off_thrust > 10 * max(tracked, 0.1)
    # The rigid model with pitch-only errors has (almost) none of that.
    sc_p = dataclasses.replace(sc, dissimilarity=dataclasses.replace(
        sc.dissimilarity, mass_scale=(1.0,) * 4, cg_offset_m=(0.0,) * 4,
        flap_stiffness_scale=(1.0,) * 4, imbalance_kg=(0.0,) * 4, tab_deg=(0.0,) * 4))
    p2 = RotorPlant(sc_p)
    t2 = jacobian(sc_p, p2.controls, Z_LABELS)
    x2 = np.linalg.lstsq(np.vstack([t2, 100.0 * np.ones(4)]),
                         np.concatenate([-z_vector(p2.steady_harmonics()), [0.0]]), rcond=1e-9)[0]
    c3 = p2.controls
    c3["offsets_deg"] = list(x2)
    c3["theta0_deg"] += 1.5
    assert z_amplitudes(z_vector(p2.steady_harmonics(c3))).mean() < 0.5 * off_thrust


def test_biot_savart_segment_against_the_infinite_line():
    # A long straight segment along x at height z = 0.5 above the point: v = G / (2 pi h).
    p = np.array([0.0, 0.0, 0.0])
    a = np.array([-1e4, 0.0, 0.5])
    b = np.array([1e4, 0.0, 0.5])
    v = segment_normal_velocity(p, a, b, core=0.0)
    assert abs(v) < 1e-12      # velocity is along y, nothing normal to the disc
    a2, b2 = np.array([0.0, -1e4, 0.0]), np.array([0.0, 1e4, 0.0])
    v2 = segment_normal_velocity(np.array([0.5, 0.0, 0.0]), a2, b2, core=0.0)
    assert abs(v2) == pytest.approx(1 / (2 * np.pi * 0.5), rel=1e-6)


def test_pitt_peters_gain_matrix_in_hover_is_momentum_theory():
    lam = 0.05
    g = gain_matrix(0.0, lam, lam)
    assert g[0, 0] == pytest.approx(1 / (2 * lam))
    assert g[1, 1] == pytest.approx(4 / (2 * lam) / 2)   # 4/(1 + sin a)/V, sin a = 1, V = 2 lam
    assert g[0, 2] == pytest.approx(0.0, abs=1e-12)


def test_pitt_peters_time_constants_in_hover():
    # Pitt and Peters (1981), Peters and HaQuang (1988): apparent masses 128/(75 pi) for the
    # mean state and 16/(45 pi) for the moment states; in hover L = diag(1/(2 lam), 1/lam,
    # 1/lam), so the time constants (rad) are 0.2716/lam and 0.1132/lam (twice).
    from hhcctl.hil.inflow import time_constants

    lam = 0.0317
    tc = time_constants(0.0, lam, lam)
    expected = np.array([128 / (75 * math.pi) / (2 * lam), 16 / (45 * math.pi) / lam,
                         16 / (45 * math.pi) / lam])
    np.testing.assert_allclose(tc, expected, rtol=8 * np.finfo(float).eps)
    assert tc[0] / tc[1] == pytest.approx(2.4, rel=1e-12)       # 128/150 over 16/45


def test_cli_plant_fanplot(tmp_path):
    from click.testing import CliRunner

    from hhcctl.cli import cli

    out = tmp_path / "fan.png"
    r = CliRunner().invoke(cli, ["plant", "fanplot", "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "1F 1.12/rev" in r.output and "published" in r.output
    r = CliRunner().invoke(cli, ["plant", "fanplot", "-o", str(tmp_path / "fan.txt")])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert not (tmp_path / "fan.txt").exists()


def test_stand_mode_amplifies_and_lags_each_harmonic():
    from hhcctl.hil.balance import Balance

    sc = load_scenario("hart2-forward-flight")
    bal = Balance(sc.balance.transducers, sc.balance.hub_height_m, mode_hz=70.0, mode_damping=0.1)
    hub = np.zeros((6, 2 * 8 + 1))
    hub[2, 7] = 1.0                                   # Fz 4c = 1 N, 4/rev = 70 Hz: resonance
    out = bal.dynamic(hub, 17.5)
    # At resonance H = 1 / (2 i zeta): amplitude 5, 90 deg lag (the cosine becomes a sine).
    assert out[2, 7] == pytest.approx(0.0, abs=1e-12)
    assert out[2, 8] == pytest.approx(5.0)
    assert out[2, 0] == 0.0 and np.count_nonzero(out) == 1
    rigid = Balance(sc.balance.transducers, sc.balance.hub_height_m)
    assert rigid.dynamic(hub, 17.5) is hub


def test_s4_ranges_record_the_scenarios_hhc_authority(tmp_path):
    from hhcctl.hil.simulate import simulate

    res = simulate("hart2-forward-flight", hhc={3: (1.4, -1.4), 4: (0.0, 2.0), 5: (-1.4, 1.4)},
                   revs=2, path=tmp_path / "a.tdx")
    from hhcctl.formats.tedas import read_tdx

    rec = read_tdx(res.path)
    assert not np.any(rec.status & 1)                 # no over-range at 2 deg per harmonic
    assert np.abs(rec.counts().astype(int)).max() > 3000


def test_demo_limit_out_of_range_is_bad_input(tmp_path):
    from click.testing import CliRunner

    from hhcctl.cli import cli

    r = CliRunner().invoke(cli, ["demo", "--hhc", "--limit", "0", "--no-plots",
                                 "--workdir", str(tmp_path / "d")])
    assert r.exit_code == 2 and "limit" in r.output and "Traceback" not in r.output


def test_slew_tolerance_error_bound():
    # During an actuator slew the plant stops the inflow iteration at 1e-8 instead of
    # 1e-12 (hil/plant.py _SLEW_TOL); the hub loads so obtained differ from the exact
    # periodic solution by far less than one count, and the settled state is exact.
    from hhcctl.hil.controls import applied_vector
    from hhcctl.hil.elastic_rotor import InflowPath
    from hhcctl.hil.plant import _SLEW_TOL

    p = RotorPlant("hart2-forward-flight")
    m = p.model
    u = p._u.copy()
    worst = 0.0
    for k in range(4):                                   # four slew points, 0.114 deg apart
        u = u.copy()
        u[3 + 4 + 2:] += 0.1143 * np.array([1, -1, 1, 1, -1, 1])
        loose = m.steady(u, tol=_SLEW_TOL)[0]
        m.rotor._path = InflowPath()                     # an independent, cold solve
        exact = m.steady(u)[0]
        worst = max(worst, float(np.max(np.abs(loose - exact))))
    assert 0.0 < worst < 2e-4                            # newtons
    assert worst < 0.01 * p.scale[:4].min()              # under 1 % of one Z count
    # A target reached: the plant's settled loads are the exact solution at the target.
    c = p.controls
    c["hhc_deg"]["4"] = [0.3, -0.2]
    p.set_controls(c)
    keys = set(p._cache)
    p.run(2)                                             # 0.3 deg at 0.114 deg/rev: slewing
    assert set(p._cache) == keys and not p.settled       # nothing cached on the way
    p.settle()
    target = applied_vector(c, 4)
    m.rotor._path = InflowPath()
    np.testing.assert_allclose(p._hub, m.steady(target)[0], rtol=0, atol=1e-7)


def test_prandtl_glauert_factor_known_values():
    from hhcctl.errors import InputError
    from hhcctl.hil.unsteady_aero import prandtl_glauert

    np.testing.assert_allclose(prandtl_glauert([0.0, 0.6, 0.8]), [1.0, 1.25, 1.0 / 0.6])
    # held constant above the cap (0.9 by default): 1 / sqrt(0.19)
    np.testing.assert_allclose(prandtl_glauert([0.95, 1.2]), 1.0 / math.sqrt(0.19))
    with pytest.raises(InputError):
        prandtl_glauert(0.5, mach_cap=1.0)


def test_compressible_hover_thrust_is_blade_element_theory_with_prandtl_glauert():
    # Hover, torsionally stiff blade (no elastic twist): the section angle of attack is
    # theta(x) - lambda / x with Pitt-Peters' uniform inflow, so the thrust is the
    # blade-element integral of rho/2 c a0 / sqrt(1 - (M_tip x)^2) (Omega R x)^2 (theta - lambda/x),
    # integrated here independently (scipy quad) at the model's own inflow.
    from scipy.integrate import quad

    theta = 8.0
    model, rp = _hover_model(theta, compressibility=True, gj=1e6)
    u = np.zeros(n_applied(4))
    u[0] = theta
    hub, state = model.steady_hub(u)
    lam = state[0]
    m_tip = rp.omega * rp.radius_m / rp.speed_of_sound_m_s
    assert m_tip == pytest.approx(0.646, abs=0.001)          # Mach-scaled: 17.5 Hz, R = 2 m

    def dT(x):
        th = math.radians(theta + rp.twist_deg * (x - 0.75))
        return (0.5 * rp.air_density * rp.chord_m * rp.lift_slope / math.sqrt(1 - (m_tip * x) ** 2)
                * model.tip_speed ** 2 * (x * x * th - x * lam) * rp.radius_m)

    expected = rp.blades * quad(dT, rp.root_cutout, rp.tip_loss)[0]
    assert hub[2].mean() == pytest.approx(expected, rel=2e-4)
    # and it is more than the incompressible rotor's at the same collective (3802 N vs 3468 N;
    # the larger inflow takes back part of the 1.2x mean slope gain)
    inc, _ = _hover_model(theta, gj=1e6)
    assert hub[2].mean() > 1.05 * inc.steady_hub(u)[0][2].mean()


def test_apparent_mass_with_wagner_is_theodorsen():
    # A 2-D section in harmonic pitch (about the quarter chord) and plunge: the model's
    # section loads -- circulatory lift on the 3/4-chord upwash through Jones' Wagner
    # approximation, plus ApparentMass -- against Theodorsen's complete solution (h down,
    # elastic axis a = -1/2, Bisplinghoff-Ashley-Halfman ch. 5), C(k) from Hankel functions.
    from hhcctl.hil.unsteady_aero import ApparentMass

    rho, c, v = 1.225, 0.121, 150.0
    b, a = c / 2, -0.5
    am = ApparentMass(rho, c)
    for k in (0.05, 0.2, 0.5, 1.0, 2.0):
        d = 1j * k * v / b                                   # d/dt of e^{i omega t}
        t0, w0 = 0.02, (0.3 - 0.1j) * b                      # pitch (rad), plunge up (m)
        w34 = v * t0 - d * w0 + 0.5 * c * d * t0
        nc = am.mass * d * (v * t0 - d * w0 + 0.25 * c * d * t0)
        lift = np.pi * rho * c * v * WAGNER.frequency_response([k])[0] * w34 + nc
        moment = am.moment(v, d * d * w0, d * t0, d * d * t0)
        h, cth = -w0, theodorsen([k])[0]
        circ_th = 2 * np.pi * rho * v * b * cth * (v * t0 + d * h + b * (0.5 - a) * d * t0)
        lift_th = np.pi * rho * b ** 2 * (d * d * h + v * d * t0 - b * a * d * d * t0) + circ_th
        moment_th = np.pi * rho * b ** 2 * (b * a * d * d * h - v * b * (0.5 - a) * d * t0
                                            - b ** 2 * (1 / 8 + a ** 2) * d * d * t0)
        # the non-circulatory parts are the same expression; the totals differ by Jones' C(k)
        assert nc == pytest.approx(lift_th - circ_th, rel=1e-12)
        assert abs(lift - lift_th) < 0.03 * abs(lift_th), k
        assert moment == pytest.approx(moment_th, rel=1e-12)
    # At k = 2 the apparent mass is most of the lift: leaving it out would fail the check.
    assert abs(nc) > 0.5 * abs(lift_th)


def test_blades_of_one_design_are_built_once_and_equal_their_own_build():
    # Issue 22: identical blades share one build of their modes and factorised operators;
    # what they share is bit for bit what each blade's own build gives, and blades of
    # another design (the tracking rotor's) still get their own.
    s4 = load_scenario("hart2-forward-flight")
    m = ElasticRotorModel(dataclasses.replace(s4.rotor, wake="none"), s4.condition, s4.dissimilarity)
    assert all(bl.inv is m.blades[0].inv for bl in m.blades)
    own = m._build_design(2)
    for name in ("inv", "mass", "stiff", "phi_a", "tor_a", "lag_op", "u_m"):
        np.testing.assert_array_equal(getattr(m.blades[2], name), getattr(own, name))
    trk = load_scenario("paper-hover-tracking")
    mt = ElasticRotorModel(trk.rotor, trk.condition, trk.dissimilarity)
    assert len({id(bl.inv) for bl in mt.blades}) == 3          # blades 1 and 4 are one design
    own = mt._build_design(1)
    np.testing.assert_array_equal(mt.blades[1].inv, own.inv)
    np.testing.assert_array_equal(mt.blades[3].tab, mt._with_own_terms(own, 3).tab)
    assert mt.blades[1].tab.max() > 0 and mt.blades[0].tab.max() == 0    # own tab kept
