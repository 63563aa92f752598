"""``liva-fsw tune --method pattern``: the compass / pattern search (poll z +- h e_i, move to the best
lower point, else halve h) on its own, its flags, and resuming an interrupted run."""
import json

import numpy as np
import pytest

from liva_fsw.app import engine, tune
from test_tune_cases import _args  # noqa: E402  (the tune CLI's parser, shared)


def _batch(f, log=None):
    def fb(zs):
        js = [float(f(np.asarray(z))) for z in zs]
        if log is not None:
            log.append((np.array(zs).copy(), js))
        return js
    return fb


def test_poll_points_are_clipped_and_the_centre_is_left_out():
    ps = tune.PatternSearch([-1.0, 0.0, -3.0], [2.0, 5.0, 0.0], h0=0.5, min_step=0.1, J0=1.0)
    pts, labels = ps.ask()
    # variable 1 sits on its lower bound, variable 2 on its upper one: one poll point each
    assert labels == ["+0", "-0", "+1", "-2"]
    np.testing.assert_allclose(pts, [[0.5, 0, 0], [-0.5, 0, 0], [0, 0.5, 0], [0, 0, -0.5]])
    ps.tell([2.0, 3.0, 0.5, 0.7])                       # "+1" is lower: moved, then the extrapolation
    assert ps.J == 0.5 and ps.h == 0.5 and ps.phase == "extra"
    (p,), lab = ps.ask()
    assert lab == ["extrapolate"] and np.allclose(p, [0, 1.0, 0])
    ps.tell([0.9])                                      # not lower: stays at the accepted point
    np.testing.assert_allclose(ps.z, [0, 0.5, 0])
    assert ps.phase == "poll" and ps.J == 0.5
    pts, _ = ps.ask()
    ps.tell([1.0] * len(pts))                           # nothing lower: the step halves
    assert ps.h == 0.25 and np.allclose(ps.z, [0, 0.5, 0])
    with pytest.raises(ValueError, match="3 values for 5 points"):
        ps.ask()
        ps.tell([1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="hold the start"):
        tune.PatternSearch([0.5], [1.0], 1.0, 0.1, 0.0)


def test_a_non_finite_j_is_never_accepted():
    ps = tune.PatternSearch([-2.0], [2.0], 1.0, 0.1, J0=1.0)
    ps.ask()
    ps.tell([float("nan"), float("nan")])
    assert ps.J == 1.0 and ps.h == 0.5 and np.all(ps.z == 0)


def test_finds_a_bounded_quadratic_minimum_and_never_goes_up():
    target = np.array([1.3, -0.7, 2.0, 9.0])            # the last one is outside the box: it ends on the bound
    zlo, zhi = np.full(4, -3.0), np.full(4, 3.0)
    log = []
    z, J, it = tune.pattern_minimise(_batch(lambda z: np.sum((z - target) ** 2), log), zlo, zhi, h0=1.0,
                                     min_step=1 / 64, max_iter=200)
    best = np.clip(target, zlo, zhi)
    assert np.max(np.abs(z - best)) <= 1 / 32 + 1e-12
    assert J == pytest.approx(np.sum((z - target) ** 2))
    assert it < 200
    J0 = log[0][1][0]
    assert J <= J0 and min(min(js) for _, js in log) >= J - 1e-12


def test_never_returns_above_its_start_on_a_rough_objective():
    rng = np.random.default_rng(3)
    for trial in range(20):
        offs = rng.normal(size=5)
        bumps = rng.uniform(0, 4, size=5)
        noise = {}

        def f(z):        # rough, with a deterministic "seed noise" (the same z gives the same J)
            key = tuple(np.round(z, 9))
            noise.setdefault(key, float(rng.normal(scale=0.3)))
            return float(np.sum((z - offs) ** 2 + np.sin(bumps * z * 7)) + noise[key])

        J0 = f(np.zeros(5))
        z, J, _ = tune.pattern_minimise(_batch(f), np.full(5, -2.0), np.full(5, 2.0), h0=1.0, max_iter=30)
        assert J <= J0 and J == pytest.approx(f(z))
        assert np.all(np.abs(z) <= 2.0)


def test_extrapolation_follows_a_slope_further():
    f = _batch(lambda z: -z[0])                          # lower to the right, up to the bound 3
    z, J, it = tune.pattern_minimise(f, [-1.0, -1.0], [3.0, 1.0], h0=1.0, min_step=0.25, max_iter=2)
    assert z[0] == pytest.approx(3.0)                    # 0 -> 1 (poll) -> 2 (extrapolated) -> 3 (poll; 4 clips to 3)
    z2, _, _ = tune.pattern_minimise(f, [-1.0, -1.0], [3.0, 1.0], h0=1.0, min_step=0.25, max_iter=2,
                                     extrapolate=False)
    assert z2[0] == pytest.approx(2.0)


def test_bad_flags_are_refused_with_exit_2(capsys):
    assert tune.run(_args(method="pattern", popsize="8")) == 2
    assert "--popsize is a CMA-ES setting" in capsys.readouterr().err
    assert tune.run(_args(method="pattern", cma_seed="3")) == 2
    assert "--cma-seed is a CMA-ES setting" in capsys.readouterr().err
    assert tune.run(_args(method="pattern", sigma0="0.5", min_step="1")) == 2
    assert "--min-step 1 is above --sigma0 0.5" in capsys.readouterr().err
    assert tune.run(_args(min_step="0.1")) == 2
    assert "--min-step is a pattern-search setting" in capsys.readouterr().err
    assert tune.run(_args(no_extrapolate=True)) == 2
    assert "--no-extrapolate is a pattern-search setting" in capsys.readouterr().err
    for bad in (dict(method="nelder-mead"), dict(method="pattern", min_step="0"),
                dict(method="pattern", min_step="nan")):
        with pytest.raises(SystemExit) as e:
            _args(**bad)
        assert e.value.code == 2


_COMMON = dict(scenario="worst-case", controller="hybrid", method="pattern", seeds="101", param_seeds="1001",
               duration="0.5", freeze="y,z,phi,theta,psi", no_windows=True, no_filter=True, workers="1",
               no_report=True, quiet=True, generations="3")


@pytest.mark.slow
def test_an_interrupted_pattern_run_resumes_to_the_same_result(tmp_path, monkeypatch, capsys):
    # the whole run, uninterrupted
    ck_full = tmp_path / "full.json"
    assert tune.run(_args(checkpoint=str(ck_full), out=str(tmp_path / "full.toml"), **_COMMON)) == 0
    full = json.loads(ck_full.read_text())
    assert full["config"]["method"] == "pattern" and len(full["iterations"]) == 3
    assert full["best"]["J"] <= full["start"]["J"]
    assert all(rec["J"] <= full["start"]["J"] for rec in full["iterations"])
    text = (tmp_path / "full.toml").read_text()
    assert text.startswith("# Tuned by liva-fsw tune (pattern search on Dask)") and "--method pattern" in text

    # the same run, killed in the middle of its second iteration after 2 of its runs came back
    monkeypatch.setattr(tune, "CHECKPOINT_FLUSH_S", 0.0)
    real, calls = engine.run_many, []

    def dies_mid_iteration(client, specs, *, on_result=None, **kw):
        calls.append(len(specs))
        if len(calls) < 3:
            return real(client, specs, on_result=on_result, **kw)
        seen = []

        def cb(j, res):
            on_result(j, res)
            seen.append(j)
            if len(seen) == 2:
                raise KeyboardInterrupt
        return real(client, specs, on_result=cb, **kw)

    monkeypatch.setattr(engine, "run_many", dies_mid_iteration)
    ck = tmp_path / "ck.json"
    with pytest.raises(KeyboardInterrupt):
        tune.run(_args(checkpoint=str(ck), out=str(tmp_path / "a.toml"), **_COMMON))
    mid = json.loads(ck.read_text())
    assert len(mid["iterations"]) == 1 and len(mid["pending"]) == 2
    monkeypatch.setattr(engine, "run_many", real)
    assert tune.run(_args(checkpoint=str(ck), resume=True, out=str(tmp_path / "b.toml"), **_COMMON)) == 0
    done = json.loads(ck.read_text())
    assert done["best"] == full["best"] and done["runs"] == full["runs"]      # nothing re-run, same search
    assert [r["J"] for r in done["iterations"]] == [r["J"] for r in full["iterations"]]
    assert [r["poll"]["z"] for r in done["iterations"]] == [r["poll"]["z"] for r in full["iterations"]]
    assert "resumed" in capsys.readouterr().err

    # a resume with other settings, or as CMA-ES, is refused
    assert tune.run(_args(checkpoint=str(ck), resume=True, out=str(tmp_path / "c.toml"),
                          **dict(_COMMON, min_step="0.25"))) == 2
    assert "min_step" in capsys.readouterr().err
    cma = {k: v for k, v in _COMMON.items() if k != "method"}
    assert tune.run(_args(checkpoint=str(ck), resume=True, out=str(tmp_path / "d.toml"), **cma)) == 2
    assert "method" in capsys.readouterr().err
    # a tampered checkpoint is caught on replay: other poll points, another step
    for k, edit in ((0, lambda rec: rec["poll"]["z"][0].__setitem__(0, 0.3)), (1, lambda rec: rec.update(h=9.0))):
        bad = json.loads(ck.read_text()) if k == 0 else json.loads(ck_full.read_text())
        edit(bad["iterations"][0])
        (tmp_path / f"bad{k}.json").write_text(json.dumps(bad))
        assert tune.run(_args(checkpoint=str(tmp_path / f"bad{k}.json"), resume=True, out=str(tmp_path / "e.toml"),
                              **dict(_COMMON, generations="4"))) == 2
        err = capsys.readouterr().err
        assert ("asked other points than the checkpoint holds at iteration 0" if k == 0
                else "replaying iteration 0 gave step") in err
