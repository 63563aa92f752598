"""``liva-fsw log plot`` on a typed log: its state is decimated (100 Hz) while the PWM is at the
control rate (1 kHz), so the PWM chatter figure takes the control channel's own times.  Before,
the state's times were handed with the control's PWM and ``log plot`` of every typed log with a
mission ended in ``ValueError: pwm_us has N samples, t has M``."""
import numpy as np

from test_log_recorder import _write

from liva_fsw.app.cli.log import flight_chatter, mission_arrays


def test_chatter_of_a_typed_log_uses_the_control_rate(tmp_path):
    p = tmp_path / "f.mcap"
    _, _, ticks, _ = _write(p, n=3000)
    a, info = mission_arrays(p)
    assert len(a["t_control"]) == len(a["pwm_us"]) > 5 * len(a["t_mission"])      # the state is decimated
    ch = flight_chatter(a, info["metadata"])
    assert ch is not None
    # the ticks' PWM is 1500 + 100 sin(i + k): its total variation per second at 1 kHz, by hand
    pwm = np.array([t[7] for t in ticks])
    tc = np.array([t[0] for t in ticks])
    keep = (tc >= a["t_control"][0] - a["t_mission"][0] + tc[0] - 1e-9)
    want = np.abs(np.diff(pwm[keep], axis=0)).sum(axis=0) / (tc[keep][-1] - tc[keep][0])
    got = np.array(list(ch["tv_us_per_s"].values()))
    assert np.allclose(got, want, rtol=0.02), (got, want)


def test_log_plot_writes_every_figure_of_a_typed_log(tmp_path):
    from argparse import Namespace

    from liva_fsw.app.cli.log import cmd_plot
    p = tmp_path / "f.mcap"
    _write(p, n=3000)
    out = tmp_path / "plots"
    assert cmd_plot(Namespace(file=str(p), out=str(out))) == 0
    names = sorted(f.name for f in out.iterdir())
    assert {"pwm_chatter.png", "scene_pool.png", "scene_reference_path.png", "scene_flown_path.png", "scene_tf.png",
            "camera.png", "tracking_errors.png"} <= set(names), names
    assert all((out / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)
