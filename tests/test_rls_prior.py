"""RLS continued from a prior (``rls_continue``) and the one T update (``identify --prior``,
the loop): the same points give the same T, P bounded, F0 re-anchored."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from hhcctl.cli import cli
from hhcctl.errors import InputError
from hhcctl.pipelines.batch_ls import batch_identify
from hhcctl.pipelines.excitation import make_schedule
from hhcctl.pipelines.identification import identify, point_record, update_from_point
from hhcctl.pipelines.rls import rls_continue
from hhcctl.pipelines.tmatrix import TMatrix
from synthetic_plant import tracking_plant, write_schedule


def _points(seed, N, noise=5.0, m=8, n=4):
    rng = np.random.default_rng(seed)
    T = rng.normal(size=(m, n)) * 300.0
    F0 = rng.normal(size=m) * 100.0
    g = rng.uniform(-0.3, 0.3, size=(N, n))
    return T, F0, g, F0 + g @ T.T + noise * rng.normal(size=(N, m))


def test_continuing_from_the_batch_fit_with_alpha_one_is_the_batch_fit_of_all_points():
    _, _, g, F = _points(0, 20)
    first = batch_identify(g[:9], F[:9])
    X = np.hstack([np.ones((9, 1)), g[:9]])
    r = rls_continue(first.T, first.F0, np.linalg.inv(X.T @ X), g[9:], F[9:],
                     forgetting=1.0, sse=first.sigma2 * first.dof, weight=9)
    full = batch_identify(g, F)
    np.testing.assert_allclose(r.T, full.T, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(r.F0, full.F0, rtol=1e-9, atol=1e-9)
    # the carried residual sum of squares is the full fit's
    np.testing.assert_allclose(r.sse, full.sigma2 * full.dof, rtol=1e-8)
    Xf = np.hstack([np.ones((20, 1)), g])
    np.testing.assert_allclose(r.P, np.linalg.inv(Xf.T @ Xf), rtol=1e-8, atol=1e-14)


def test_forgetting_is_exponentially_weighted_least_squares_with_an_intercept():
    _, _, g, F = _points(1, 16)
    alpha = 0.7
    first = batch_identify(g[:8], F[:8])
    X = np.hstack([np.ones((16, 1)), g])
    r = rls_continue(first.T, first.F0, np.linalg.inv(X[:8].T @ X[:8]), g[8:], F[8:],
                     forgetting=alpha)
    # independent: weighted normal equations, the first 8 points share the weight of
    # the prior (alpha^8), point j of the new ones alpha^(7 - j)
    w = np.concatenate([np.full(8, alpha ** 8), alpha ** (7 - np.arange(8))])
    beta = np.linalg.solve((X.T * w) @ X, (X.T * w) @ F)
    np.testing.assert_allclose(r.F0, beta[0], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(r.T, beta[1:].T, rtol=1e-9, atol=1e-9)


def test_bad_prior_shapes_and_alpha_are_refused():
    T, F0, g, F = _points(2, 6)
    with pytest.raises(InputError, match="do not fit"):
        rls_continue(T, F0, np.eye(4), g, F)
    with pytest.raises(InputError, match="forgetting"):
        rls_continue(T, F0, np.eye(5), g, F, forgetting=1.5)
    with pytest.raises(InputError, match="symmetric"):
        rls_continue(T, F0, np.triu(np.ones((5, 5))), g, F)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    T, F0 = tracking_plant(2)
    d = tmp_path_factory.mktemp("prior")
    pts = make_schedule("tracking", 0.3, 16, seed=5).points
    paths = write_schedule(d, T, F0, pts, noise=3.0)
    return d, paths


def _point(path, tm):
    from hhcctl.pipelines.analysis import analyze
    from hhcctl.controls import gamma_from_controls
    from hhcctl.atomic_files import file_sha256

    res = analyze(path, harmonics=tuple(tm.harmonics), signals=list(tm.signals))
    return (gamma_from_controls(res.controls, tm.mode, str(path)), res.vector(tm.rows),
            {"path": str(path), "sha256": file_sha256(path), "start_utc": str(res.start_utc),
             "steady": True})


def test_identify_prior_and_the_loop_give_the_same_t_from_the_same_points(recordings):
    """One owner of "update T from a new point": identify --prior (CLI) and the loop's call
    (update_from_point with the step's base recording) write the same T."""
    d, paths = recordings
    r = CliRunner().invoke(cli, ["identify", *map(str, paths[:9]), "--mode", "tracking",
                                 "-o", str(d / "T1.json")])
    assert r.exit_code == 0, r.output
    prior = TMatrix.read(d / "T1.json")
    assert prior.last_point["sha256"] in {i["sha256"] for i in prior.inputs}
    # by hand: the step from recording 9 to recording 10, base given explicitly
    r = CliRunner().invoke(cli, ["identify", "--prior", str(d / "T1.json"), "--base",
                                 str(paths[9]), str(paths[10]), "-o", str(d / "T2.json")])
    assert r.exit_code == 0, r.output
    by_hand = TMatrix.read(d / "T2.json")
    # the loop: the same two points through the library
    gb, Fb, rb = _point(paths[9], prior)
    ga, Fa, ra = _point(paths[10], prior)
    loop = update_from_point(prior, ga, Fa, base=point_record(rb["path"], rb["sha256"],
                                                              None, gb, Fb), record=ra)
    np.testing.assert_array_equal(by_hand.active, loop.tmatrix.active)
    np.testing.assert_array_equal(by_hand.F0, loop.tmatrix.F0)
    np.testing.assert_array_equal(by_hand.P, loop.tmatrix.P)
    np.testing.assert_array_equal(by_hand.noise_var, prior.noise_var)   # noise is kept
    up = by_hand.parameters["updates"][-1]
    assert up["kind"] == "step" and up["base"]["sha256"] == rb["sha256"]
    assert up["point"]["sha256"] == ra["sha256"] and by_hand.last_point["sha256"] == ra["sha256"]
    for k in ("F_predicted", "F_explained", "chi2", "prediction_error", "explained"):
        assert k in up
    # without --base it differences against T's last point, the same as the loop would
    r = CliRunner().invoke(cli, ["identify", "--prior", str(d / "T2.json"), str(paths[11]),
                                 "-o", str(d / "T3.json")])
    assert r.exit_code == 0, r.output
    g3, F3, r3 = _point(paths[11], prior)
    again = update_from_point(by_hand, g3, F3, record=r3)
    np.testing.assert_array_equal(TMatrix.read(d / "T3.json").active, again.tmatrix.active)
    assert TMatrix.read(d / "T3.json").parameters["updates"][-1]["base"]["sha256"] == ra["sha256"]


def test_a_t_without_a_last_point_re_anchors_through_the_first_recording(recordings):
    d, paths = recordings
    tm = identify(list(map(str, paths[:9])), "tracking")
    doc = tm.to_json()
    doc["version"] = 1
    for k in ("P_aug", "sse", "weight"):
        doc["covariance"].pop(k)
    doc.pop("last_point")
    (d / "T1v1.json").write_text(json.dumps(doc))
    r = CliRunner().invoke(cli, ["identify", "--prior", str(d / "T1v1.json"),
                                 *map(str, paths[9:11]), "-o", str(d / "T2v1.json")])
    assert r.exit_code == 0, r.output
    out = TMatrix.read(d / "T2v1.json")
    assert [u["kind"] for u in out.parameters["updates"]] == ["anchor", "step"]
    # the anchor changed nothing but F0; the step then learnt from 9 -> 10
    g9, F9, _ = _point(paths[9], tm)
    anchored = update_from_point(TMatrix.read(d / "T1v1.json"), g9, F9)
    np.testing.assert_array_equal(anchored.tmatrix.active, tm.active)
    np.testing.assert_allclose(anchored.tmatrix.F0, F9 - tm.active @ g9,
                               atol=1e-9 * np.abs(F9).max())


def test_p_stays_bounded_and_the_rank_holds_over_forty_uninformative_steps(recordings):
    """At forgetting 0.8 with near-zero steps P grew x1.25 per step (issue 20: over 40 steps
    its diagonal went 4 -> 7000 and the rank fell to 0). The trace bound holds it."""
    d, paths = recordings
    tm = identify(list(map(str, paths[:9])), "tracking")
    rank0 = tm.observability().rank
    rng = np.random.default_rng(4)
    g = np.asarray(tm.last_point["gamma_deg"])
    F = np.asarray(tm.last_point["F"])
    sd = np.sqrt(tm.noise_var)
    cur = tm
    for k in range(40):
        g2 = g + 1e-4 * rng.normal(size=4)              # steps well below the noise
        F2 = F + cur.active @ (g2 - g) + sd * rng.normal(size=F.size)
        cur = update_from_point(cur, g2, F2, record={"sha256": f"{k:064x}"}).tmatrix
        g, F = g2, F2
        assert np.trace(cur.P) <= cur.trace_bound * (1 + 1e-12)
    assert cur.trace_bound == pytest.approx(10.0 * np.trace(tm.P))
    assert cur.observability().rank == rank0


def test_an_exact_fit_t_is_refused_by_the_update_and_by_solve(recordings, tmp_path):
    """n + 1 points fit exactly: no noise variance is left for the update or the guard
    (issue 26: a NaN reached the JSON writer). A one-line refusal instead."""
    d, paths = recordings
    r = CliRunner().invoke(cli, ["identify", *map(str, paths[:5]), "--mode", "tracking",
                                 "-o", str(tmp_path / "T.json")])
    assert r.exit_code == 0, r.output
    json.loads((tmp_path / "T.json").read_text())               # valid JSON (nulls)
    r = CliRunner().invoke(cli, ["identify", "--prior", str(tmp_path / "T.json"),
                                 str(paths[6]), "-o", str(tmp_path / "T2.json")])
    assert r.exit_code == 1 and "no finite noise variance" in r.output, r.output
    assert r.output.count("\n") == 1 and not (tmp_path / "T2.json").exists()


def test_identify_without_mode_or_prior_is_bad_input(recordings):
    d, paths = recordings
    r = CliRunner().invoke(cli, ["identify", str(paths[0]), "-o", str(d / "x.json")])
    assert r.exit_code == 2 and "--mode" in r.output
    assert not (d / "x.json").exists()


def test_a_step_without_control_change_learns_nothing_and_writes_valid_json(recordings, tmp_path):
    d, paths = recordings
    tm = identify(list(map(str, paths[:9])), "tracking")
    lp = tm.last_point
    F = np.asarray(lp["F"]) + np.sqrt(tm.noise_var)             # same controls, some drift
    up = update_from_point(tm, np.asarray(lp["gamma_deg"]), F, record={"sha256": "9" * 64})
    assert up.kind == "step" and up.explained is None and up.chi2 is None
    np.testing.assert_array_equal(up.tmatrix.active, tm.active)
    np.testing.assert_array_equal(up.record["F_explained"], lp["F"])
    up.tmatrix.write(tmp_path / "T.json")
    assert TMatrix.read(tmp_path / "T.json").parameters["updates"][-1]["chi2"] is None
    again = update_from_point(up.tmatrix, np.asarray(lp["gamma_deg"]), F,
                              record={"sha256": "9" * 64})
    assert again.kind == "repeat"
