"""One definition of each fact (issue 9): the shared constants and lists, and the helpers that
replaced the copies, equal to what the copies computed."""
import math

import numpy as np
import pytest

from liva_fsw.core import constants as C
from liva_fsw.core.config import data_path


# ---- constants and lists -----------------------------------------------------------------------

def test_constants_are_the_defined_values():
    assert C.STANDARD_GRAVITY_M_S2 == 9.80665
    assert C.STANDARD_ATMOSPHERE_PA == 101325.0
    assert C.FRESH_WATER_DENSITY_KG_M3 == 997.0
    assert C.DOF_NAMES == ("x", "y", "z", "phi", "theta", "psi")


def test_the_driver_and_its_twin_share_water_and_gravity():
    """The ArduSub twin's pressure and the MAVLink driver's depth use the same numbers."""
    import inspect
    from liva_fsw.drivers.mavlink.attitude import MavlinkAttitude
    from liva_fsw.sim.ardusub import ArduSubBoard
    assert inspect.signature(ArduSubBoard).parameters["water_density_kg_m3"].default == C.FRESH_WATER_DENSITY_KG_M3
    drv = MavlinkAttitude({"url": "udpout:127.0.0.1:14550"})
    assert drv.water_density == C.FRESH_WATER_DENSITY_KG_M3 and drv.surface_pa == C.STANDARD_ATMOSPHERE_PA


def test_every_paper_scenario_ships_a_file_and_gains_for_every_controller():
    from liva_fsw.core.controllers import gains_path, gains_scenario
    for sc in C.SCENARIOS:
        assert data_path("scenarios", f"{sc}.toml").exists()
        assert gains_scenario(sc) == sc
        for kind in C.KINDS:
            assert gains_path(kind, sc).exists()
    assert gains_scenario("tracking-mavlink") == "tracking"


def test_scenario_files_name_a_paper_reference():
    from liva_fsw.sim.scenarios import load_scenario
    for p in data_path("scenarios").glob("*.toml"):
        assert load_scenario(p).reference in C.REFERENCES


def test_lists_are_the_ones_the_code_uses():
    from liva_fsw.core import controllers, trajectory
    from liva_fsw.app.cli import sim as cli_sim
    assert controllers.KINDS is C.KINDS
    assert sorted(cli_sim.CONTROLLERS) == sorted(C.KINDS) and cli_sim.CONTROLLERS[0] == "hybrid"
    assert C.TRAJECTORIES[:len(C.REFERENCES)] == C.REFERENCES
    for r in C.REFERENCES:
        assert trajectory.reference(r).name == r


def _choices(parser, *path):
    import argparse
    for name in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return {a.dest: a.choices for a in parser._actions if a.choices}


def test_cli_choices_come_from_the_lists():
    from liva_fsw.app.cli import build_parser
    p = build_parser()
    run = _choices(p, "run")
    assert tuple(run["controller"]) == C.KINDS and tuple(run["scenario"]) == C.SCENARIOS + C.VEHICLE_SCENARIOS
    assert tuple(run["trajectory"]) == C.TRAJECTORIES
    sitl = _choices(p, "sitl")
    assert tuple(sitl["controller"]) == C.KINDS and tuple(sitl["scenario"]) == C.SCENARIOS + C.VEHICLE_SCENARIOS
    assert tuple(_choices(p, "tune")["controller"]) == C.KINDS
    assert tuple(_choices(p, "gcs", "start")["trajectory"]) == C.TRAJECTORIES


# ---- waypoints: one validator for the config file and the start command ------------------------

def test_parse_waypoints_rules():
    from liva_fsw.core.waypoints import WaypointError, parse_waypoints
    w = parse_waypoints([[1, 2.5, -3, 90], [0, 0, 0, -360]])
    assert w.dtype == float and w.shape == (2, 4)
    assert w[0].tolist() == [1.0, 2.5, -3.0, math.pi / 2] and w[1, 3] == -2 * math.pi
    for raw, where, allowed in [
            ([], "", "non-empty"), ("x", "", "non-empty"), ([[0, 0, 0, 0]] * 1001, "", "at most 1000"),
            ([[0, 0, 0]], "[0]", "exactly 4"), ([[0, 0, 0, 0], 5], "[1]", "exactly 4"),
            ([[0, True, 0, 0]], "[0][1]", "finite"), ([[0, 0, float("nan"), 0]], "[0][2]", "finite"),
            ([[0, 0, "1", 0]], "[0][2]", "finite"), ([[1000.5, 0, 0, 0]], "[0][0]", "[-1000, 1000] m"),
            ([[0, 0, 0, 361]], "[0][3]", "[-360, 360] degrees")]:
        with pytest.raises(WaypointError) as ei:
            parse_waypoints(raw)
        assert ei.value.where == where and allowed in ei.value.allowed, (raw, ei.value)


def test_config_and_command_refuse_the_same_waypoints(tmp_path):
    """The config file and the start command share the validator (the stricter rules of both)."""
    from liva_fsw.app.daemon.commands import CommandError
    from liva_fsw.app.daemon.config import load_daemon_config
    from liva_fsw.app.daemon.mission import build_mission
    from liva_fsw.core.config import ConfigError
    text = data_path("daemon_sim.toml").read_text()
    assert "\nwaypoints = [" in text
    cfg = load_daemon_config(None)
    for bad, key in (([[0.0, 0.0, 2000.0, 0.0]], "mission.waypoints[0][2]"), ([[0.0, 0.0, 0.0, 400.0]], "mission.waypoints[0][3]")):
        lines = [("waypoints = " + str(bad)) if ln.startswith("waypoints = [") else ln for ln in text.splitlines()]
        p = tmp_path / "d.toml"
        p.write_text("\n".join(lines) + "\n")
        with pytest.raises(ConfigError) as ei:
            load_daemon_config(p)
        assert ei.value.key == key
        with pytest.raises(CommandError, match=r"start: waypoints\[0\]\[\d\] = "):
            build_mission({"trajectory": "waypoints", "waypoints": bad}, cfg.mission, np.zeros(6), 10.0)


# ---- geometry: one Rzyx, one quaternion <-> Euler pair, one angle wrap -------------------------

def _angles(n=2000, seed=3):
    rng = np.random.default_rng(seed)
    e = rng.uniform(-math.pi, math.pi, (n, 3))
    e[:, 1] /= 2.0                          # theta in [-pi/2, pi/2]: the ZYX inverse's range
    return e


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_R_from_euler_is_Rz_Ry_Rx_and_inverts():
    """The pool map's rpy (roll, pitch, yaw) and the kinematics' ZYX are one convention."""
    from liva_fsw.core.kinematics import Rzyx
    from liva_fsw.core.rotations import R_from_euler, euler_from_R
    for e in _angles():
        R = R_from_euler(e)
        assert np.array_equal(R, Rzyx(*e))
        assert np.allclose(R, _rz(e[2]) @ _ry(e[1]) @ _rx(e[0]), rtol=0, atol=1e-15)
        assert np.allclose(euler_from_R(R), e, rtol=0, atol=1e-9)


def test_quaternion_round_trip_and_conventions():
    from liva_fsw.core.rotations import R_from_euler, euler_from_quat, quat_from_euler
    for e in _angles():
        q = quat_from_euler(e)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
        assert np.allclose(euler_from_quat(q), e, rtol=0, atol=1e-9)
        w, x, y, z = q                           # Hamilton, scalar first: R(q) == R_b^n(Theta)
        Rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                       [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                       [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        assert np.allclose(Rq, R_from_euler(e), rtol=0, atol=1e-12)
    assert np.allclose(quat_from_euler([0, 0, math.pi / 2]), [math.sqrt(0.5), 0, 0, math.sqrt(0.5)])


def test_device_quaternion_orders_wrap_the_one_conversion():
    """VN-100 (x, y, z, w), MAVLink (w, x, y, z), Foxglove {x, y, z, w}: only the order differs."""
    from liva_fsw.app.flightlog import _orientation
    from liva_fsw.core.rotations import euler_from_quat, quat_from_euler
    from liva_fsw.drivers import vn100_protocol as vn
    for e in _angles(200):
        w, x, y, z = quat_from_euler(e)
        assert vn.quaternion_from_euler(e).tolist() == [x, y, z, w]
        assert np.array_equal(vn.euler_from_quaternion([x, y, z, w]), euler_from_quat([w, x, y, z]))
        assert _orientation(e) == {"w": w, "x": x, "y": y, "z": z}


def test_wrap_pi_is_the_kernels_wrap():
    from liva_fsw.core.kinematics import wrap_angle, wrap_pi
    a = np.concatenate([np.random.default_rng(0).uniform(-50, 50, 2000), [-math.pi, math.pi, 0.0, 3 * math.pi]])
    w = wrap_pi(a)
    assert np.all((w >= -math.pi) & (w < math.pi))
    assert np.array_equal(w, [wrap_angle(float(v)) for v in a])             # compiled == numpy, bit for bit
    assert all(float(wrap_pi(float(v))) == (v + math.pi) % (2 * math.pi) - math.pi for v in a)   # == math on floats


def test_current_in_body_is_the_plants_current():
    from liva_fsw.core.model import current_body
    from liva_fsw.sim.runner import current_in_body
    rng = np.random.default_rng(5)
    eta = np.concatenate([rng.normal(size=(300, 3)), _angles(300)], axis=1)
    cur = rng.normal(size=(300, 3))
    out = current_in_body(eta, cur)
    for k in range(300):
        assert np.array_equal(out[k], current_body(eta[k], cur[k]))


# ---- neutral until confirmed: one predicate, one blocking loop ----------------------------------

class _Board:
    """A thruster output whose board reports neutral only after ``lag`` neutral commands."""

    def __init__(self, lag, report=True):
        from liva_fsw.core.ports import ThrusterOutput

        class Out(ThrusterOutput):
            def _open(self):
                pass

            def _close(self):
                pass

            def _send(self, pwm):
                self.n += 1

            def output(self):
                if not report:
                    return None
                return self.pwm_neutral + (0.0 if self.n >= lag else 50.0)
        self.out = Out({"channels": 2})
        self.out.n = 0


def test_pwm_is_neutral_predicate():
    from liva_fsw.core.ports import NEUTRAL_TOL_US, pwm_is_neutral
    n = np.array([1500.0, 1500.0])
    assert NEUTRAL_TOL_US == 1.0
    assert pwm_is_neutral([1501.0, 1499.0], n) and not pwm_is_neutral([1501.01, 1500.0], n)
    assert not pwm_is_neutral([np.nan, 1500.0], n) and pwm_is_neutral([1502.0, 1500.0], n, 2.0)


def test_confirm_neutral_commands_until_the_board_reports_it():
    b = _Board(lag=3)
    assert b.out.confirm_neutral(5.0, poll_s=0.0) is True
    assert b.out.n == 3 and b.out.last_commanded.tolist() == [1500.0, 1500.0]
    assert _Board(lag=10**9).out.confirm_neutral(0.0, poll_s=0.0) is False
    silent = _Board(lag=0, report=False).out
    assert silent.confirm_neutral(5.0) is None and silent.n == 1


def test_the_daemon_and_the_sweep_use_the_shared_predicate():
    from liva_fsw.app.daemon.output import Output
    b = _Board(lag=1)
    o = Output(b.out, pipe=None, table=None, esc_period=0.02)
    assert o.output_is_neutral() is False
    b.out.neutral()
    assert o.output_is_neutral() is True
    assert Output(_Board(0, report=False).out, None, None, 0.02).output_is_neutral() is False


# ---- TOML written by a TOML writer ------------------------------------------------------------

def test_gains_source_with_quotes_backslashes_and_newlines_round_trips(tmp_path):
    from liva_fsw.core.controllers import load_gains
    g = load_gains("hybrid")
    g.source = 'liva-fsw tune --note "a \'quoted\' word" C:\\gains\\new.toml\nsecond line\ttab """ \\" end'
    p = tmp_path / "g.toml"
    p.write_text(g.to_toml())
    back = load_gains("hybrid", p)
    assert back.source == g.source
    assert np.array_equal(back.G, np.array([[float(f"{v:.6g}") for v in row] for row in g.G]))
    assert (back.window_position_s, back.integral_limit) == (g.window_position_s, g.integral_limit)


def test_written_files_keep_their_headers_and_read_back(tmp_path):
    import tomllib
    from liva_fsw.calib.bench_instruments import LoadCellCal, load_loadcell, save_loadcell
    from liva_fsw.drivers.camera_model import load_camera
    from liva_fsw.drivers.pool_map import floor_grid, load_map, write_map
    p = tmp_path / "lc.toml"
    cal = LoadCellCal(12.5, 1234.5678, 0.3, 0.15, -1.0)
    save_loadcell(cal, p, 'made by "someone"\nsecond line')
    assert p.read_text().splitlines()[:2] == ['# made by "someone"', "# second line"]
    assert load_loadcell(p) == cal
    cam = load_camera()
    p = tmp_path / "cam.toml"
    p.write_text(cam.to_toml('camera "A"\\B'))
    assert p.read_text().startswith('# camera "A"\\B\n')
    c2 = load_camera(p)
    assert np.array_equal(c2.K, cam.K) and np.allclose(c2.mount_R, cam.mount_R, atol=1e-9)
    p = write_map(floor_grid(dictionary="DICT_4X4_1000"), tmp_path / "map.toml", "a map\n\nthird")
    assert p.read_text().startswith("# a map\n#\n# third\n")
    assert len(load_map(p).markers) == len(tomllib.loads(p.read_text())["marker"])


# ---- driver options: one way (Section over the options table) ----------------------------------

def _option_error(make, key):
    from liva_fsw.core.config import ConfigError
    from liva_fsw.core.ports import DriverError, DriverOptionError
    with pytest.raises(DriverOptionError) as ei:
        make()
    e = ei.value
    assert isinstance(e, ConfigError) and isinstance(e, DriverError)
    assert e.key == key, (e.key, key)
    assert f"{key} = " in str(e) and e.allowed
    return e


def test_every_driver_names_its_bad_option_the_same_way():
    from liva_fsw.core.vehicle import load_vehicle
    from liva_fsw.drivers.camera_model import load_camera
    from liva_fsw.drivers.mavlink import MavlinkAttitude, MavlinkThrusters
    from liva_fsw.drivers.pool_map import load_map
    from liva_fsw.drivers.pose_mapper import PoseMapper
    from liva_fsw.drivers.vn100 import Vn100
    from liva_fsw.sim.camera_twin import SimWorldPoseMapper
    from liva_fsw.sim.thruster_bench import SimBenchThrusterOutput
    from liva_fsw.sim.twins import SimAttitude, SimPosition, SimThrusters
    from liva_fsw.sim.world import SimWorld
    url = "udpout:127.0.0.1:9"
    _option_error(lambda: Vn100({}), "drivers.attitude.options.port")
    _option_error(lambda: Vn100({"port": "/dev/null", "target_baud": 1234}), "drivers.attitude.options.target_baud")
    _option_error(lambda: Vn100({"port": "/dev/null", "rate_hz": 30}), "drivers.attitude.options.rate_hz")
    _option_error(lambda: Vn100({"port": "/dev/null", "autobaud": "yes"}), "drivers.attitude.options.autobaud")
    _option_error(lambda: MavlinkAttitude({"url": url, "rate_hz": 0}), "drivers.attitude.options.rate_hz")
    _option_error(lambda: MavlinkThrusters({"url": ""}), "drivers.thrusters.options.url")
    _option_error(lambda: MavlinkThrusters({"url": url, "pwm_min_us": [1100] * 5}), "drivers.thrusters.options.pwm_min_us")
    _option_error(lambda: SimBenchThrusterOutput({"bench_channel": 9}), "drivers.thrusters.options.bench_channel")
    cam, pm = load_camera(), load_map()
    _option_error(lambda: PoseMapper({"min_markers": 0}, true_pose=lambda t: np.zeros(6), camera=cam, pool_map=pm),
                  "drivers.position.options.min_markers")
    _option_error(lambda: PoseMapper({"source": {"kind": "v4l2", "device": 1.5}}, camera=cam, pool_map=pm),
                  "drivers.position.options.source.device")
    world = SimWorld(load_vehicle())
    _option_error(lambda: SimAttitude({"rate_hz": 0}, world=world), "drivers.attitude.options.rate_hz")
    _option_error(lambda: SimPosition({"fail_mode": "melt"}, world=world), "drivers.position.options.fail_mode")
    _option_error(lambda: SimThrusters({"latency_s": 5}, world=world), "drivers.thrusters.options.latency_s")
    _option_error(lambda: SimWorldPoseMapper({"fps": 0}, world=world), "drivers.position.options.fps")
