"""Pool-map files and tools (issue 11, "Pose mapper and pool-map tools").

* the sheet's text says where the top of the code points from the marker's own rotation: a floor
  marker with ``rpy_deg = [180, 0, 90]`` has its top toward pool +x (north); the old text said
  "-y (west)" for every floor marker, 90 deg off;
* a map is refused with a marker outside the pool, below the floor, above the surface, facing
  into the floor or a wall, or with a misspelt key (they all loaded silently);
* ``grid --out`` into a missing folder, ``sheets --ids abc``, ``--ids 5-2``, ids not in the map,
  a bad ``--x-range``: one line and exit status 2 each (tracebacks, "0 sheets" with status 0,
  and status 1 before).
"""
from __future__ import annotations

import numpy as np
import pytest

from liva_fsw.app.cli import main as cli_main
from liva_fsw.calib.pool_map import sheet_figure, top_of_code
from liva_fsw.core.config import ConfigError
from liva_fsw.core.rotations import R_from_euler, euler_from_R
from liva_fsw.drivers.pool_map import FACE_ROTATIONS, Marker, floor_grid, parse_map


def doc_with(marker: dict, **pool):
    d = floor_grid(marker_side_m=0.2, spacing_m=0.5, x_range_m=(-1.0, 1.0), y_range_m=(-1.0, 1.0),
                   wall_markers=False, depth_m=3.0, pool_margin_m=0.5)
    d["pool"].update(pool)
    d["marker"] = [marker]
    return d


def marker(rpy, pos=(0.0, 0.0, 1.1), mid=0):
    return Marker(mid, np.array(pos, float), R_from_euler(np.radians(rpy)), 0.2)


@pytest.mark.parametrize("rpy,words", [
    ([180.0, 0.0, 0.0], "pool -y (west)"),
    ([180.0, 0.0, 90.0], "pool +x (north)"),
    ([180.0, 0.0, -90.0], "pool -x (south)"),
    ([180.0, 0.0, 180.0], "pool +y (east)"),
])
def test_top_of_code_follows_the_rotation(rpy, words):
    assert top_of_code(marker(rpy)) == words


def test_wall_markers_top_toward_the_surface():
    for face, R in FACE_ROTATIONS.items():
        if face != "floor":
            assert top_of_code(Marker(0, np.zeros(3), R, 0.2)) == "pool -z (up, the surface)"


def test_sheet_text_for_a_rotated_floor_marker():
    m = parse_map(doc_with({"id": 3, "position_m": [0.0, 0.0, 1.1], "rpy_deg": [180.0, 0.0, 90.0]}))
    fig, _ = sheet_figure(m, m.markers[3], "A4")
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert any("Top of the code toward pool +x (north)" in t for t in texts), texts


@pytest.mark.parametrize("mk,key,words", [
    ({"id": 0, "position_m": [3.0, 0.0, 1.1], "rpy_deg": [180.0, 0.0, 0.0]}, "marker[0].position_m", "inside the pool: x"),
    ({"id": 0, "position_m": [0.0, -2.0, 1.1], "rpy_deg": [180.0, 0.0, 0.0]}, "marker[0].position_m", "inside the pool: y"),
    ({"id": 0, "position_m": [0.0, 0.0, 1.6], "rpy_deg": [180.0, 0.0, 0.0]}, "marker[0].position_m", "not below the floor"),
    ({"id": 0, "position_m": [0.0, 0.0, -2.5], "rpy_deg": [180.0, 0.0, 0.0]}, "marker[0].position_m", "under water"),
    ({"id": 0, "position_m": [0.0, 0.0, 1.1], "rpy_deg": [0.0, 0.0, 0.0]}, "marker[0].rpy_deg", "into the floor"),
    ({"id": 0, "position_m": [1.5, 0.0, 0.0], "rpy_deg": [90.0, 0.0, 90.0]}, "marker[0].rpy_deg", "north wall"),
    ({"id": 0, "position_m": [0.0, 0.0, 1.1], "rpy_dg": [180.0, 0.0, 0.0]}, "marker[0].rpy_deg", "misspelling"),
    ({"id": 0, "position_m": [0.0, 0.0, 1.1], "rpy_deg": [180.0, 0.0, 0.0], "side_mm": 200}, "marker[0].side_mm",
     "did you mean 'side_m'"),
])
def test_bad_markers_refused(mk, key, words):
    with pytest.raises(ConfigError) as ei:
        parse_map(doc_with(mk), "m.toml")
    msg = str(ei.value)
    assert f"m.toml: {key} = " in msg and words in msg, msg


def test_good_wall_marker_and_free_marker_load():
    rpy = [round(float(a), 6) for a in np.degrees(euler_from_R(FACE_ROTATIONS["north"]))]
    parse_map(doc_with({"id": 0, "position_m": [1.5, 0.0, 0.0], "rpy_deg": rpy}))
    parse_map(doc_with({"id": 0, "position_m": [0.0, 0.0, 0.5], "rpy_deg": [0.0, 0.0, 0.0]}))   # on a post: any way


def test_misspelt_pool_key_refused():
    d = doc_with({"id": 0, "position_m": [0.0, 0.0, 1.1], "rpy_deg": [180.0, 0.0, 0.0]})
    d["pool"]["floor_depth_m"] = 1.1
    with pytest.raises(ConfigError, match=r"pool\.floor_depth_m = 1\.1: an unknown key"):
        parse_map(d, "m.toml")


@pytest.mark.parametrize("argv,words", [
    (["grid", "--out", "{tmp}/missing/pool_map.toml"], "the folder {tmp}/missing does not exist"),
    (["grid", "--out", "{tmp}"], "is a folder"),
    (["grid", "--x-range", "1,a", "--out", "{tmp}/m.toml"], "--x-range: a range must look like"),
    (["grid", "--y-range", "2,1", "--out", "{tmp}/m.toml"], "needs finite numbers with max > min"),
    (["sheets", "--ids", "abc", "--out-dir", "{tmp}/s"], "--ids: 'abc' is not an id"),
    (["sheets", "--ids", "5-2", "--out-dir", "{tmp}/s"], "--ids: range '5-2' runs backwards"),
    (["sheets", "--ids", "9999", "--out-dir", "{tmp}/s"], "--ids: 9999 not in"),
    (["sheets", "--ids", "1", "--out-dir", "{tmp}/no/such/dir"], "does not exist"),
    (["sheets", "--map", "{tmp}/nomap.toml", "--out-dir", "{tmp}/s"], "file does not exist"),
])
def test_cli_errors_one_line_exit_2(tmp_path, capsys, argv, words):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code = cli_main(["calib", "pool-map", *argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert words.replace("{tmp}", str(tmp_path)) in err and "Traceback" not in err and err.count("\n") == 1, err


def test_cli_sheets_for_a_range(tmp_path, capsys):
    assert cli_main(["calib", "pool-map", "sheets", "--ids", "2-4,7", "--out-dir", str(tmp_path / "s")]) == 0
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == [f"marker_{i:04d}.png" for i in (2, 3, 4, 7)]
