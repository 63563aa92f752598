"""Reporting over many seeds (`liva-fsw sim --seeds`) and the chatter figure in `liva-fsw sim`'s
outputs."""
import argparse
import json

import numpy as np
import pytest

from liva_fsw.app.cli import sim as cli_sim


def _sim(capsys, *argv):
    p = argparse.ArgumentParser()
    cli_sim.register(p.add_subparsers())
    a = p.parse_args(["sim", *argv])
    code = a.func(a)
    return code, capsys.readouterr()


def test_one_run_reports_chatter_in_json_and_tables(capsys):
    code, out = _sim(capsys, "--scenario", "worst-case", "--controller", "hybrid", "--duration", "1", "--json",
                     "--trajectory", "r2-pool")
    assert code == 0
    r = json.loads(out.out)["worst-case"]["hybrid"]
    c = r["chatter"]
    assert set(c["tv_us_per_s"]) == {"T1", "T2", "T3", "T4", "T5", "T6"}
    assert c["tv_us_per_s_mean"] > 0 and 0 <= c["at_limit_share_max"] <= 1
    assert r["status"] == "ok" and "peak_position_error_m" in r
    code, out = _sim(capsys, "--scenario", "tracking", "--controller", "pid", "--duration", "1", "--markdown")
    assert code == 0 and "PWM TV µs/s (mean)" in out.out and "at limit % (max)" in out.out


def test_seed_options_are_checked(capsys):
    code, out = _sim(capsys, "--seeds", "1-3", "--seed", "2")
    assert code == 2 and "not both" in out.err
    code, out = _sim(capsys, "--seeds", "3-1")
    assert code == 2 and "--seeds" in out.err
    code, out = _sim(capsys, "--seeds", "1-2", "--plot", "/tmp/x")
    assert code == 2 and "--plot" in out.err


def test_summary_median_worst_and_failed_runs():
    def run(seed, x, status="ok"):
        m = {"status": status, "seed": seed}
        if status == "ok":
            m.update(iae={a: x for a in ("x", "y", "z", "phi", "theta", "psi")},
                     itae={a: 2 * x for a in ("x", "y", "z", "phi", "theta", "psi")}, isci=10 * x, ivci=x,
                     chatter={"tv_us_per_s_mean": 100 * x, "tv_us_per_s_max": 200 * x, "at_limit_share_max": 0.1})
        return m
    s = cli_sim.summarise([run(1, 1.0), run(2, 3.0), run(3, 2.0), run(4, 0, "diverged")])
    assert s["median"]["iae_x"] == 2.0 and s["worst"]["iae_x"] == 3.0 and s["worst_seed"]["isci"] == 2
    assert s["n_ok"] == 3 and s["failed"] == [{"seed": 4, "status": "diverged"}]
    paper = {"iae": [2.5, 1.0, 9, 9, 9, 9], "itae": [0] * 6, "isci": 25.0, "ivci": 1}
    d = cli_sim.dominance(s, paper)
    assert d["iae"]["x"] and not d["iae"]["y"] and d["isci"] and not d["all"]


@pytest.mark.slow
def test_seeds_run_on_the_engine_and_report_median_and_worst(capsys):
    code, out = _sim(capsys, "--scenario", "tracking", "--controller", "hybrid", "--seeds", "1-3", "--duration", "1",
                     "--workers", "1", "--json", "--quiet")
    assert code == 0, out.err
    doc = json.loads(out.out)
    h = doc["results"]["tracking"]["hybrid"]
    assert doc["seeds"] == [1, 2, 3] and h["n_ok"] == 3 and sorted(r["seed"] for r in h["runs"]) == [1, 2, 3]
    vals = [r["iae"]["x"] for r in h["runs"]]
    assert h["median"]["iae_x"] == pytest.approx(np.median(vals)) and h["worst"]["iae_x"] == pytest.approx(max(vals))
    assert "at_or_below_paper" in h and h["paper"]["isci"] == 2.036
    # the seeds are really different runs
    assert len({round(v, 9) for v in vals}) == 3
