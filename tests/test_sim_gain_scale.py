"""liva-fsw sim --gain-scale S: every axis' K_P, K_I, K_D times S, the same run as a gains file
written that way by hand; in the single-run and the many-seed paths alike (the many-seed path
hands the workers TOML, as it does for any gains file)."""
from __future__ import annotations

import json

import pytest

from liva_fsw.app.cli import main
from liva_fsw.core.constants import DOF_NAMES
from liva_fsw.core.controllers import load_gains


def _run(capsys, argv):
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_gain_scale_is_a_hand_scaled_gains_file(tmp_path, capsys):
    g = load_gains("hybrid")
    for ax in DOF_NAMES:
        g.set(ax, K_P=g.get(ax, "K_P") * 0.5, K_I=g.get(ax, "K_I") * 0.5, K_D=g.get(ax, "K_D") * 0.5)
    f = tmp_path / "half.toml"
    f.write_text(g.to_toml())
    base = ["sim", "--scenario", "tracking", "--controller", "hybrid", "--duration", "3", "--json", "--quiet"]
    scaled = _run(capsys, base + ["--gain-scale", "0.5"])["tracking"]["hybrid"]
    by_hand = _run(capsys, base + ["--gains", str(f)])["tracking"]["hybrid"]
    plain = _run(capsys, base)["tracking"]["hybrid"]
    # (the file holds 6 significant digits, the scaled gains in memory all of theirs)
    assert scaled["iae"] == pytest.approx(by_hand["iae"], rel=1e-4)
    assert scaled["isci"] == pytest.approx(by_hand["isci"], rel=1e-4)
    assert scaled["iae"] != plain["iae"]
    seeds = _run(capsys, base + ["--gain-scale", "0.5", "--seeds", "1", "--workers", "1"])
    seeds_hand = _run(capsys, base + ["--gains", str(f), "--seeds", "1", "--workers", "1"])

    a, b = seeds["results"]["tracking"]["hybrid"], seeds_hand["results"]["tracking"]["hybrid"]
    assert a["median"] == b["median"] and a["worst"] == b["worst"]


def test_a_gain_scale_out_of_range_is_refused(capsys):
    for bad in ("0", "-1", "1e9", "nan"):
        with pytest.raises(SystemExit):
            main(["sim", "--gain-scale", bad, "--duration", "1"])
        assert "--gain-scale" in capsys.readouterr().err
