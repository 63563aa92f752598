"""The robust tuner's pieces: cases (noise seed x model-parameter seed), disjoint seed sets, the
decision variables, the objective, and resuming from a checkpoint."""
import argparse
import json

import numpy as np
import pytest

from liva_fsw.app import engine, tune
from liva_fsw.core.constants import DOF_NAMES
from liva_fsw.core.vehicle import load_vehicle
from liva_fsw.sim.scenarios import load_scenario, realise


def _real(sc, **kw):
    v = load_vehicle()
    return realise(sc, v.params, v.thruster_names, np.zeros(6), duration_s=1.0, **kw)


def test_param_seed_draws_the_vehicle_apart_from_the_noise():
    sc = load_scenario("worst-case")
    a = _real(sc, seed=5, param_seed=1001)
    b = _real(sc, seed=6, param_seed=1001)
    c = _real(sc, seed=5, param_seed=1002)
    pa, pb, pc = (r.plant_params.added_mass for r in (a, b, c))
    np.testing.assert_array_equal(pa, pb)                 # same vehicle, other noise
    assert not np.array_equal(a.noise, b.noise)
    np.testing.assert_array_equal(a.noise, c.noise)       # same noise, other vehicle
    assert not np.array_equal(pa, pc)
    # through the scenario too (how the engine passes it to simulate)
    d = _real(sc.with_(param_seed=1001), seed=9)
    np.testing.assert_array_equal(d.plant_params.added_mass, pa)
    # without a param seed the draw is the seed's own, as before
    e1, e2 = _real(sc, seed=5), _real(sc, seed=5)
    np.testing.assert_array_equal(e1.plant_params.added_mass, e2.plant_params.added_mass)
    assert not np.array_equal(e1.plant_params.added_mass, pa)
    with pytest.raises(ValueError, match="param_seed"):
        _real(sc, seed=5, param_seed=-1)


def test_seed_lists_and_disjoint_sets():
    assert engine.parse_seeds("101-104,110") == [101, 102, 103, 104, 110]
    assert engine.format_seeds([1, 2, 3, 7, 9, 10]) == "1-3,7,9-10"
    for bad in ("", "x", "4-2", "1,,2", "-1"):
        with pytest.raises(ValueError):
            engine.parse_seeds(bad)
    engine.check_disjoint([101, 102], range(1, 21))
    with pytest.raises(ValueError, match="overlap on 5,20"):
        engine.check_disjoint([5, 20, 101], range(1, 21))


def _args(**kw):
    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    tune.register(sub)
    argv = ["tune", "-o", kw.pop("out", "/nonexistent/g.toml")]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}"] + ([] if v is True else [str(v)])
    return p.parse_args(argv)


def test_tuning_on_a_report_seed_is_refused(capsys):
    assert tune.run(_args(seeds="1-3")) == 2
    assert "overlap on 1-3" in capsys.readouterr().err
    assert tune.run(_args(seeds="101-102", report_seeds="100-102")) == 2
    assert tune.run(_args(resume=True)) == 2
    assert "--resume needs --checkpoint" in capsys.readouterr().err


def test_variables_include_feedforward_and_windows():
    from liva_fsw.core.controllers import load_gains
    lay = tune.layout_for("hybrid")
    assert ("x", "alpha") in lay and ("z", "beta") in lay and ("psi", "alpha") not in lay
    assert lay[-2:] == [("estimator", "window_position_s"), ("estimator", "window_attitude_s")]
    assert ("estimator", "window_position_s") not in tune.layout_for("pid", windows=False)
    base = load_gains("hybrid", scenario="worst-case")
    x0, lo, hi, step = tune.space(base, lay, 0.7, 0.3)
    assert np.all(lo <= x0) and np.all(x0 <= hi)
    g = tune.apply_x(base, x0, lay)
    np.testing.assert_allclose(g.G[:5], np.clip(base.G[:5], -0.3, None), rtol=1e-9, atol=1e-12)
    assert g.window_position_s == pytest.approx(base.window_position_s)
    x = x0.copy()
    x[lay.index(("x", "alpha"))] = 0.2
    x[lay.index(("estimator", "window_attitude_s"))] = np.log10(0.25)
    g = tune.apply_x(base, x, lay)
    assert g.get("x", "alpha") == pytest.approx(0.2) and g.window_attitude_s == pytest.approx(0.25)


def test_objective_counts_effort_chatter_and_failures():
    w = {"effort": 0.02, "chatter": 0.5, "max_error": 2.0}
    ok = {"status": "ok", "iae": {a: 1.0 for a in "abcdef"}, "isci": 100.0, "duration_s": 10.0,
          "chatter": {"full_swings_per_s": 4.0, "at_limit_share_mean": 0.5}, "peak_position_error_m": 0.5}
    assert tune.run_objective(ok, w) == pytest.approx(6 + 2 + 0.5 * 4.5)
    assert tune.run_objective(dict(ok, peak_position_error_m=3.0), w) == pytest.approx(6 + 2 + 2.25 + 100)
    early = tune.run_objective({"status": "diverged", "simulated_s": 2.0, "duration_s": 10.0}, w)
    late = tune.run_objective({"status": "diverged", "simulated_s": 8.0, "duration_s": 10.0}, w)
    assert early > late > 1e3
    assert tune.aggregate([1.0, 3.0], 0.5) == pytest.approx(0.5 * 2 + 0.5 * 3)


@pytest.mark.slow
def test_resume_replays_the_checkpoint_and_carries_on(tmp_path):
    ck = tmp_path / "ck.json"
    common = dict(scenario="worst-case", seeds="101", param_seeds="1001", duration="1", popsize="4",
                  workers="1", no_report=True, quiet=True, checkpoint=str(ck), cma_seed="7")
    assert tune.run(_args(generations="1", out=str(tmp_path / "a.toml"), **common)) == 0
    first = json.loads(ck.read_text())
    assert len(first["generations"]) == 1 and first["runs"] == 1 + 4
    assert tune.run(_args(generations="2", resume=True, out=str(tmp_path / "b.toml"), **common)) == 0
    second = json.loads(ck.read_text())
    assert len(second["generations"]) == 2 and second["runs"] == 1 + 4 + 4
    assert second["generations"][0] == first["generations"][0]        # replayed, not re-run
    # a fresh run with the same seed asks the same second generation: the resume was exact
    ck2 = tmp_path / "ck2.json"
    assert tune.run(_args(generations="2", out=str(tmp_path / "c.toml"), **dict(common, checkpoint=str(ck2)))) == 0
    fresh = json.loads(ck2.read_text())
    np.testing.assert_allclose(fresh["generations"][1]["z"], second["generations"][1]["z"])
    # other options: refused, naming the option
    assert tune.run(_args(generations="3", resume=True, out=str(tmp_path / "d.toml"),
                          **dict(common, effort_weight="0.1"))) == 2


def test_run_case_reports_a_bad_run_instead_of_raising():
    sc = engine.scenario_text("tracking")
    bad = engine.run_spec(scenario=sc, controller="hybrid", gains_toml='controller = "hybrid"\n[axis.x]\nK_P = -1\n',
                          seed=101, duration_s=0.5)
    r = engine.run_case(bad)
    assert r["status"].startswith("error: ConfigError") and "K_P" in r["status"] and r["seed"] == 101
    from liva_fsw.core.controllers import gains_path
    good = engine.run_spec(scenario=sc, controller="hybrid", gains_toml=gains_path("hybrid", "tracking").read_text(),
                           seed=101, param_seed=1001, duration_s=0.5, reference="r1-pool")
    r = engine.run_case(good)
    assert r["status"] == "ok" and r["simulated_s"] == pytest.approx(0.5) and r["param_seed"] == 1001
    assert set(r["chatter"]["tv_us_per_s"]) == {"T1", "T2", "T3", "T4", "T5", "T6"}
    assert r["worker"].startswith("local-")


def test_filter_a_and_freeze_variables():
    """The command filters (one time constant for x, y, z, one for the angles) and, on request, the
    ultra-local a are tuned; a frozen axis keeps its gains."""
    from liva_fsw.core.controllers import load_gains
    lay = tune.layout_for("hybrid", filters=True, tune_a=True, freeze=("theta",))
    assert lay[-2:] == [("filter", "position"), ("filter", "attitude")]
    assert ("x", "a") in lay and ("psi", "a") in lay and not any(ax == "theta" for ax, _ in lay)
    assert ("x", "a") not in tune.layout_for("pid", tune_a=True)          # PID has no a
    base = load_gains("hybrid", scenario="worst-case")
    for ax in DOF_NAMES:
        base.set(ax, filter_s=0.0)
    x0, lo, hi, step = tune.space(base, lay, 0.7, 0.3)
    i = lay.index(("filter", "position"))
    assert 10 ** x0[i] == pytest.approx(tune.FILTER_START_S)             # off in the file: starts at FILTER_START_S
    x = x0.copy()
    x[i] = np.log10(0.05)
    x[lay.index(("filter", "attitude"))] = np.log10(0.01)
    x[lay.index(("y", "a"))] = np.log10(3.0)
    g = tune.apply_x(base, x, lay)
    assert [g.get(a, "filter_s") for a in DOF_NAMES] == pytest.approx([0.05] * 3 + [0.01] * 3)
    assert g.get("y", "a") == pytest.approx(3.0)
    assert g.get("theta", "K_P") == base.get("theta", "K_P")
    assert "filter_s = 0.05" in g.to_toml()


def test_freeze_names_an_axis(capsys):
    assert tune.run(_args(freeze="theta,pitch")) == 2
    assert "--freeze 'pitch'" in capsys.readouterr().err
