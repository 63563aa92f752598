"""The command filter of the i-PID (``filter_s`` per axis): off by default and then exactly the
old law; on, it is a first-order low-pass of u that F_hat sees through the applied command."""
import numpy as np
import pytest

from liva_fsw.core.controllers import G_FILTER, load_gains
from liva_fsw.core.pipeline import ControlPipeline
from liva_fsw.core.trajectory import hold
from liva_fsw.core.vehicle import load_vehicle
from liva_fsw.sim.plant import Plant


def _noisy_hold(filter_s: float, T: float = 6.0, dt: float = 1e-3, seed: int = 5):
    """Hold station with +-0.1 m / +-2.3 deg measurement noise (the worst case's), hybrid."""
    v = load_vehicle()
    g = load_gains("hybrid", scenario="worst-case")
    for ax in ("x", "y", "z", "phi", "theta", "psi"):
        g.set(ax, filter_s=filter_s)
    pipe = ControlPipeline(v, g, "hybrid", dt)
    plant = Plant(v, eta0=np.zeros(6))
    rng = np.random.default_rng(seed)
    sig = np.array([0.1, 0.1, 0.1, 0.04, 0.04, 0.04]) / 3
    ref = hold(np.zeros(6))
    pwm, u = [], []
    for k in range(int(T / dt)):
        t = k * dt
        out = pipe.tick(t, ref.eval(t), plant.eta + rng.normal(0, sig), dt)
        assert out.ok and np.all(np.isfinite(out.pwm_us))
        plant.step(dt, out.pwm_us)
        pwm.append(out.pwm_us.copy())
        u.append(out.u.copy())
    return np.array(pwm), np.array(u), plant


def test_filter_off_by_default_and_in_old_files(tmp_path):
    import re
    from liva_fsw.core.controllers import data_path
    old = tmp_path / "old.toml"                                              # a file without filter_s
    old.write_text(re.sub(r"(?m)^(filter_s|predict_s) = .*\n", "", data_path("gains", "vehicle", "hybrid.toml").read_text()))
    assert not re.search(r"(?m)^filter_s", old.read_text())
    g = load_gains("hybrid", old)
    assert np.all(g.G[G_FILTER] == 0.0)
    assert all(g.get(ax, "filter_s") == 0.0 for ax in ("x", "psi"))
    shipped = load_gains("hybrid", scenario="worst-case")                  # the tuned worst case has one
    assert np.all(shipped.G[G_FILTER] > 0.0)


def test_filter_is_a_first_order_lowpass_of_u():
    """Constant demand: after a step the filtered u approaches it as 1 - (T/(T+dt))^k."""
    from liva_fsw.core.controllers import CS_ROWS, G_ROWS, ROW, control_law
    G = np.zeros((G_ROWS, 6))
    G[ROW["K_P"]] = 1.0
    G[ROW["a"]] = 1.0
    G[ROW["filter_s"]] = 0.05
    cs = np.zeros((CS_ROWS, 6))
    y = np.zeros(6)
    ref = np.zeros((3, 6))
    ref[0] = 0.5                               # e = 0.5: u_raw = K_P e = 0.5 (PID mode 0)
    u, fh, e = np.zeros(6), np.zeros(6), np.zeros(6)
    dt = 1e-3
    for k in range(1, 51):
        control_law(dt, y, y, y, y, ref, G, cs, np.zeros(6), 1.0, u, fh, e)
        cs[2] = u                              # the tick commits u as the filter's state (CS_U)
        assert u[0] == pytest.approx(0.5 * (1 - (0.05 / 0.051) ** k), rel=1e-9)


def test_filter_cuts_the_noise_chatter():
    p0, u0, _ = _noisy_hold(0.0)
    p1, u1, plant = _noisy_hold(0.05)
    tv0 = np.mean(np.abs(np.diff(p0[1000:], axis=0)).sum(axis=0))
    tv1 = np.mean(np.abs(np.diff(p1[1000:], axis=0)).sum(axis=0))
    assert tv1 < tv0 / 4, (tv0, tv1)
    assert np.all(np.abs(plant.eta[:3]) < 0.3)           # and still holds station
