"""The divergence guard and the update after each step, on a synthetic linear plant."""

import numpy as np
import pytest

from hhcctl.loop.guard import (GuardSettings, GuardState, final_fallback, judge, load_norm,
                               noise_allowance)
from hhcctl.pipelines.controller import ControlSpec, Controller
from hhcctl.pipelines.response_correction import fit_phase_gain, rotate_rows
from hhcctl.pipelines.rls import rls_increment
from synthetic_plant import ROWS, tracking_plant

LABELS = [f"dtheta_0{b}" for b in range(1, 5)]


def _judge(state, before, after, pred, allowance=1.0, settings=GuardSettings()):
    n = lambda F: load_norm(ROWS, F)  # noqa: E731
    return judge(state, settings, gamma_after=np.full(4, 0.1), norm_before=n(before),
                 norm_after=n(after), F_before=before, F_pred=pred, F_after=after,
                 allowance=allowance)


def test_a_rise_beyond_the_noise_reverts_then_a_second_one_stops():
    F = np.full(8, 10.0)
    st = GuardState.start(GuardSettings(), np.zeros(4), load_norm(ROWS, F))
    assert st.gain == 0.2
    # within the allowance: not a divergence, and the step missed its prediction: same gain
    d = _judge(st, F, F * 1.01, F * 0.5, allowance=2.0)
    assert d.action == "continue" and not d.diverged and st.gain == 0.2
    d = _judge(st, F, F * 1.2, F * 0.5)
    assert d.action == "revert" and d.diverged and d.revert_to == [0.0] * 4
    assert st.gain == pytest.approx(0.2 * 0.35)
    d = _judge(st, F, F * 1.2, F * 0.5)
    assert d.action == "stop" and "rose again" in d.reason


def test_a_step_that_met_its_prediction_relaxes_the_gain_and_becomes_the_best_point():
    F = np.full(8, 10.0)
    st = GuardState.start(GuardSettings(), np.zeros(4), load_norm(ROWS, F))
    d = _judge(st, F, F * 0.8, F * 0.79)
    assert d.action == "continue" and d.met_prediction and st.gain == pytest.approx(0.8)
    assert st.best_gamma == [0.1] * 4 and st.best_norm == pytest.approx(load_norm(ROWS, F * 0.8))
    _judge(st, F * 0.8, F * 0.1, F * 0.1)
    assert st.gain == 1.0
    # the run ends on a worse point: back to the best one
    assert final_fallback(st, load_norm(ROWS, F * 0.9), 1.0) == [0.1] * 4
    assert final_fallback(st, load_norm(ROWS, F * 0.1), 1.0) is None
    assert noise_allowance(ROWS, np.full(8, 2.0), 3.0) == pytest.approx(3.0 * np.sqrt(32.0))


def test_phase_gain_fit_recovers_a_rotation_and_ignores_mean_rows():
    rows = ROWS + ["Fz.0"]
    rng = np.random.default_rng(1)
    p = rng.normal(size=9)
    a = rotate_rows(p, rows, 100.0, 1.3)
    a[-1] = 1e3                                          # a mean row does not count
    pg = fit_phase_gain(rows, p, a)
    assert pg.phase_deg == pytest.approx(100.0) and pg.gain == pytest.approx(1.3)
    assert pg.residual_ratio < 1e-12
    assert fit_phase_gain(rows, np.zeros(9), a) is None


def _run(phase, gain, *, update, guard, steps=6, seed=0, noise=1.5):
    """The loop's step logic (controller, update, guard) on F = F0 + T_true gamma + noise."""
    T, F0 = tracking_plant(seed)
    T_true = rotate_rows(T, ROWS, phase, gain)
    rng = np.random.default_rng(seed)
    plant = lambda g: F0 + T_true @ g + noise * rng.normal(size=8)  # noqa: E731
    That, P, nv = T.copy(), np.eye(4) * 5.0, np.full(8, noise ** 2)
    settings = GuardSettings(first_gain=0.2 if guard else 1.0)
    g = np.zeros(4)
    F = plant(g)
    base = load_norm(ROWS, F)
    st = GuardState.start(settings, g, base)
    allow = noise_allowance(ROWS, nv, settings.z)
    ratios, actions = [], []

    def update_t(That, P, g0, F0_, g1, F1):
        pred = That @ (g1 - g0)
        if np.linalg.norm(pred) >= 3.0 * np.sqrt(2 * nv.sum()):
            pg = fit_phase_gain(ROWS, pred, F1 - F0_)
            if pg.residual_ratio < 0.5:
                That = rotate_rows(That, ROWS, pg.phase_deg, pg.gain)
        u = rls_increment(That, P, g1 - g0, F1 - F0_, nv, forgetting=0.8)
        return u.T, u.P

    for _ in range(steps):
        spec = ControlSpec.from_defaults("tracking", LABELS, ROWS, That, 0.3, thrust="free")
        gn = Controller(spec).step(st.gain * F, g).gamma
        Fn = plant(gn)
        if update:
            That, P = update_t(That, P, g, F, gn, Fn)
        ratios.append(load_norm(ROWS, Fn) / base)
        if not guard:
            g, F = gn, Fn
            continue
        d = judge(st, settings, gamma_after=gn, norm_before=load_norm(ROWS, F),
                  norm_after=load_norm(ROWS, Fn), F_before=F, F_pred=F + That @ (gn - g),
                  F_after=Fn, allowance=allow)
        actions.append(d.action)
        if d.action in ("revert", "stop"):
            g2 = np.array(d.revert_to)
            F2 = plant(g2)
            if update:
                That, P = update_t(That, P, gn, Fn, g2, F2)
            ratios.append(load_norm(ROWS, F2) / base)
            g, F = g2, F2
            if d.action == "stop":
                break
        else:
            g, F = gn, Fn
    return ratios, actions


def test_frozen_t_with_full_steps_diverges_under_a_100_deg_error():
    ratios, _ = _run(100.0, 1.0, update=False, guard=False, steps=3)
    assert max(ratios) > 1.4                            # the table: worse, no warning


@pytest.mark.parametrize("phase,gain", [(100.0, 1.0), (60.0, 1.5), (90.0, 0.7), (0.0, 1.0)])
def test_update_and_guard_converge_without_a_step_above_125_pct(phase, gain):
    ratios, actions = _run(phase, gain, update=True, guard=True)
    assert max(ratios) <= 1.25, ratios
    assert min(ratios) <= 0.1, ratios
    assert "stop" not in actions


def test_the_guard_alone_reverts_and_stops_when_t_is_never_updated():
    ratios, actions = _run(150.0, 1.0, update=False, guard=True, steps=6)
    assert "revert" in actions and actions[-1] == "stop"
    assert ratios[-1] <= 1.05                           # left at the best point recorded


# -- by hand: the step policy rebuilt from T's update history (issue 20) ---------------

def _by_hand(phase, gain, steps, *, seed=0, noise=1.5, limit=0.6):
    """solve -> apply -> record -> identify --prior -> solve, through the library calls the
    commands make (StepPolicy.from_tmatrix, the rank check, the controller with the
    policy's gain, update_from_point) on F = F0 + T_true gamma + noise."""
    from hhcctl.pipelines.identification import update_from_point
    from hhcctl.pipelines.proposal import check_resolves
    from hhcctl.pipelines.step_policy import StepPolicy
    from hhcctl.pipelines.tmatrix import TMatrix

    T, F0 = tracking_plant(seed)
    T_true = rotate_rows(T, ROWS, phase, gain)
    rng = np.random.default_rng(seed)
    plant = lambda g: F0 + T_true @ g + noise * rng.normal(size=8)  # noqa: E731
    tm = TMatrix(mode="tracking", rows=ROWS, columns=LABELS, populated=[True] * 4, T=T.copy(),
                 F0=F0.copy(), P=np.eye(4) * 5.0, noise_var=np.full(8, noise ** 2),
                 trace_bound=200.0)
    obs = tm.observability()
    tm.quality["rank"] = {"effective_rank": obs.rank, "snr_min": 3.0,
                          "resolved": int(np.sum(obs.snr >= 6.0))}
    g = np.zeros(4)
    F = plant(g)
    base = load_norm(ROWS, F)
    tm = update_from_point(tm, g, F, anchor=True, record={"sha256": "base"}).tmatrix
    ratios, rules, ranks = [], [], []
    for k in range(steps):
        nxt = StepPolicy.from_tmatrix(tm).next()
        rules.append(nxt.rule)
        if nxt.action == "stop":
            break
        if nxt.action == "revert":
            gn = np.array(nxt.revert_to)
        else:
            obs = tm.observability()
            check_resolves(tm, obs)
            spec = ControlSpec.from_defaults("tracking", LABELS, ROWS, obs.truncate(tm.active),
                                             limit, thrust="free", weight_T=tm.active)
            gn = Controller(spec).step(nxt.gain * F, g).gamma
        F = plant(gn)
        tm = update_from_point(tm, gn, F, record={"sha256": f"{k:064x}"}).tmatrix
        ranks.append(tm.observability().rank)
        ratios.append(load_norm(ROWS, F) / base)
        g = gn
    return ratios, rules, ranks


@pytest.mark.parametrize("phase,gain,within", [(60.0, 0.6, 6), (100.0, 0.5, 8)])
def test_by_hand_on_a_plant_it_was_not_identified_on(phase, gain, within):
    ratios, rules, ranks = _by_hand(phase, gain, within)
    assert rules[0] == "first-step"
    assert max(ratios) <= 1.25, ratios
    assert min(ratios[:within]) <= 0.10, ratios            # >= 90 % within the steps
    assert min(ranks) >= 2


def test_forty_steps_by_hand_never_rise_and_never_lose_the_rank():
    """The issue's flaw of the loop's old update: at forgetting 0.8 with near-zero steps P
    grew x1.25 per step; the rank fell to 0 at step 35 and steps 36-37 gave -40.7 % and
    -157.9 %."""
    ratios, rules, ranks = _by_hand(60.0, 0.6, 40)
    assert len(ratios) == 40 and "stop" not in rules
    assert max(ratios) <= 1.25, ratios
    assert min(ranks) >= 2, ranks


def test_the_policy_reverts_then_stops_from_t_history_as_the_loop_does():
    """A T whose response is turned 150 deg is never corrected (updates off): the policy
    rebuilt from the history reverts after the first rise and stops after the second,
    with the revert's recording not judged as a step."""
    from hhcctl.pipelines.identification import update_from_point
    from hhcctl.pipelines.step_policy import StepPolicy
    from hhcctl.pipelines.tmatrix import TMatrix

    T, F0 = tracking_plant(0)
    tm = TMatrix(mode="tracking", rows=ROWS, columns=LABELS, populated=[True] * 4, T=T.copy(),
                 F0=F0.copy(), P=np.eye(4) * 5.0, noise_var=np.full(8, 1.0), trace_bound=200.0)
    g0 = np.zeros(4)
    tm = update_from_point(tm, g0, F0, anchor=True, record={"sha256": "b"}).tmatrix
    assert StepPolicy.from_tmatrix(tm).next().rule == "first-step"
    up = lambda tm, g, F, sha: update_from_point(tm, g, F, record={"sha256": sha},  # noqa
                                                 correct=False).tmatrix
    g1 = np.array([0.1, 0.0, -0.1, 0.0])
    tm = up(tm, g1, 1.6 * F0, "s1")                           # the loads rose
    nxt = StepPolicy.from_tmatrix(tm).next()
    assert nxt.action == "revert" and nxt.rule == "revert" and nxt.revert_to == [0.0] * 4
    tm = up(tm, g0, F0, "r1")                                  # the revert's recording
    nxt = StepPolicy.from_tmatrix(tm).next()
    assert nxt.action == "step" and nxt.rule == "damped" and nxt.gain == pytest.approx(0.07)
    tm = up(tm, np.array([0.0, 0.05, 0.0, -0.05]), 1.5 * F0, "s2")   # rose again
    nxt = StepPolicy.from_tmatrix(tm).next()
    assert nxt.action == "stop" and "rose again" in nxt.reason
