"""The paper's simulation scenarios (§4.1 tracking, §4.2 worst case) as data files, and their
seeded realisation: the random current, measurement noise, model uncertainty, disturbances and
thruster faults of one run, drawn from one ``numpy.random.Generator`` so a run is repeatable.

Scenario files live in ``liva_fsw/data/scenarios/<name>.toml``; ``load_scenario`` also takes a path.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liva_fsw.core.config import ConfigError, Section, data_path, load_toml
from liva_fsw.core.model import RigidBodyParams
from liva_fsw.core.constants import REFERENCES


@dataclass(frozen=True)
class Disturbance:
    name: str
    force_ned_n: np.ndarray
    t_start_s: float
    t_end_s: float


@dataclass(frozen=True)
class ThrusterFault:
    thruster: str
    capacity: float
    t_start_s: float
    known_to_allocator: bool


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    reference: str
    duration_s: float
    rate_hz: float
    seed: int
    speed_mean: float
    speed_spread: float
    angle_mean: float        # rad
    angle_spread: float      # rad
    correlation_time_s: float
    position_noise_max_m: float
    attitude_noise_max_rad: float
    initial_error: np.ndarray   # (6,) m, rad
    uncertainty: float
    esc_rate_hz: float = 0.0            # 0: every control tick reaches the thrusters
    actuation_latency_s: float = 0.0    # command on the wire -> the board's output (median with p99)
    # [actuation] latency_p99_s: with it, each command's latency is drawn log-normal with the
    # median latency_s and this 99th percentile (the board's measured spread); 0: fixed latency
    actuation_latency_p99_s: float = 0.0
    # [actuation] thruster_dynamics: the plant's thrusters follow the calibration file's dynamics
    # (dead time, spin-up/-down, slew limit; liva_fsw.sim.plant); false: thrust follows PWM at once
    thruster_dynamics: bool = False
    # [actuation] thrust_model: with thruster dynamics, F_hat's command history carries the
    # calibration's model of them (liva_fsw.core.thrust_response), as the vehicle's daemon does;
    # false: F_hat takes the command for the thrust (the paper's assumption)
    thrust_model: bool = True
    # [sensors]: the estimator's samples at the sensors' rates, latencies and stamps (as the
    # daemon gets them from its drivers); the defaults are the paper's ideal 1 kHz, no latency
    imu_rate_hz: float = 0.0            # 0: the control rate
    imu_latency_s: float = 0.0
    imu_stamp: str = "capture"          # "capture": stamped when measured; "reception": when received
    camera_rate_hz: float = 0.0
    camera_latency_s: float = 0.0
    camera_stamp: str = "capture"
    # the shipped gains set that flies this scenario (liva_fsw/data/gains/<gains>/); "": the
    # scenario's own name if it has one, else tracking (liva_fsw.core.controllers.gains_scenario)
    gains: str = ""
    disturbances: tuple[Disturbance, ...] = ()
    faults: tuple[ThrusterFault, ...] = ()
    path: str = ""
    # Seed of the model-uncertainty draw, apart from the noise seed (the tuner's model-parameter
    # draws).  None: the draw comes from the run's own seed, after the current and the noise (so
    # every (scenario, seed) gives the numbers it always gave).
    param_seed: int | None = None
    # [model] paper_ac_sign: the paper's printed sign of eq. 13's A_c term for the plant and the
    # observer (None: the vehicle file's choice; see liva_fsw.core.model).
    paper_ac_sign: bool | None = None

    def with_(self, **kw) -> "Scenario":
        from dataclasses import replace
        return replace(self, **kw)


def load_scenario(name_or_path: str | Path) -> Scenario:
    p = Path(name_or_path)
    if not p.suffix:
        p = data_path("scenarios", f"{name_or_path}.toml")
        if not p.exists():
            known = sorted(q.stem for q in p.parent.glob("*.toml"))
            raise ConfigError(None, "scenario", str(name_or_path), "one of " + ", ".join(known) + " or a .toml path")
    doc = Section(load_toml(p), p)
    cur = doc.sub("current")
    noise = doc.sub("noise")
    ini = doc.sub("initial")
    unc = doc.sub("uncertainty")
    dists = []
    for s in (doc.sub_list("disturbance") if doc.has("disturbance") else []):
        t0 = s.number("t_start_s", lo=0, hi=1e5)
        t1 = s.number("t_end_s", float("inf")) if s.has("t_end_s") else float("inf")
        if t1 <= t0:
            raise ConfigError(p, s._key("t_end_s"), t1, f"> t_start_s = {t0:g}")
        dists.append(Disturbance(s.string("name", "disturbance"), s.vector("force_ned_n", 3, lo=-1e3, hi=1e3), t0, t1))
    faults = []
    for s in (doc.sub_list("thruster_fault") if doc.has("thruster_fault") else []):
        faults.append(ThrusterFault(s.string("thruster"), s.number("capacity", lo=0, hi=1),
                                    s.number("t_start_s", lo=0, hi=1e5), s.boolean("known_to_allocator", False)))
    mdl = doc.sub("model", {})
    paper_ac = mdl.boolean("paper_ac_sign") if mdl.has("paper_ac_sign") else None
    act = doc.sub("actuation", {})
    rate = doc.number("rate_hz", lo=1, hi=1e5)
    esc = act.number("esc_rate_hz", rate, lo=1, hi=rate)
    lat = act.number("latency_s", 0.0, lo=0.0, hi=1.0)
    p99 = act.number("latency_p99_s", 0.0, lo=0.0, hi=1.0)
    if p99 and p99 < lat:
        raise ConfigError(p, "actuation.latency_p99_s", p99, f">= latency_s = {lat:g} (or 0: a fixed latency)")
    sen = doc.sub("sensors", {})
    stamps = ("capture", "reception")
    sensors = dict(
        imu_rate_hz=sen.number("imu_rate_hz", rate, lo=1, hi=rate),
        imu_latency_s=sen.number("imu_latency_s", 0.0, lo=0.0, hi=0.5),
        imu_stamp=sen.string("imu_stamp", "capture", choices=stamps),
        camera_rate_hz=sen.number("camera_rate_hz", rate, lo=1, hi=rate),
        camera_latency_s=sen.number("camera_latency_s", 0.0, lo=0.0, hi=0.5),
        camera_stamp=sen.string("camera_stamp", "capture", choices=stamps))
    gains = doc.string("gains", "")
    if gains and not data_path("gains", gains).is_dir():
        known = sorted(q.name for q in data_path("gains").iterdir() if q.is_dir())
        raise ConfigError(p, "gains", gains, "a shipped gains set: one of " + ", ".join(known))
    sc = Scenario(
        esc_rate_hz=esc, actuation_latency_s=lat, actuation_latency_p99_s=p99,
        thruster_dynamics=act.boolean("thruster_dynamics", False),
        thrust_model=act.boolean("thrust_model", True), gains=gains, **sensors,
        name=doc.string("name"), description=doc.string("description", ""),
        reference=doc.string("reference", choices=REFERENCES),
        duration_s=doc.number("duration_s", lo=0, lo_open=True, hi=1e5),
        rate_hz=doc.number("rate_hz", lo=1, hi=1e5),
        seed=doc.integer("seed", 1, lo=0, hi=2**32 - 1),
        speed_mean=cur.number("speed_mean_m_s", lo=0, hi=5),
        speed_spread=cur.number("speed_spread_m_s", lo=0, hi=5),
        angle_mean=np.radians(cur.number("angle_mean_deg", lo=-360, hi=360)),
        angle_spread=np.radians(cur.number("angle_spread_deg", lo=0, hi=360)),
        correlation_time_s=cur.number("correlation_time_s", lo=0, lo_open=True, hi=1e5),
        position_noise_max_m=noise.number("position_max_m", lo=0, hi=10),
        attitude_noise_max_rad=np.radians(noise.number("attitude_max_deg", lo=0, hi=90)),
        initial_error=np.concatenate([ini.vector("position_error_m", 3, lo=-50, hi=50),
                                      np.radians(ini.vector("attitude_error_deg", 3, lo=-90, hi=90))]),
        uncertainty=unc.number("fraction", lo=0, hi=0.9),
        disturbances=tuple(dists), faults=tuple(faults), path=str(p), paper_ac_sign=paper_ac)
    doc.finish()
    return sc


def scenario_gains(sc: Scenario) -> str:
    """The shipped gains set (``liva_fsw/data/gains/<set>/``) that flies a scenario: its file's
    ``gains`` key, else its own name for the paper's scenarios, else ``tracking``."""
    from liva_fsw.core.controllers import gains_scenario
    return sc.gains or gains_scenario(sc.name)


def _bounded_gauss_markov(rng, n, dt, mean, spread, tau):
    """First-order Gauss-Markov process x_dot = -(x - mean)/tau + w, stationary std spread/2,
    started at a uniform draw in mean +- spread and reflected into that band."""
    x = np.empty(n)
    if spread == 0.0:
        x[:] = mean
        return x
    sigma = spread / 2.0
    phi = np.exp(-dt / tau)
    q = sigma * np.sqrt(1.0 - phi * phi)
    w = rng.standard_normal(n)
    v = mean + rng.uniform(-spread, spread)
    lo, hi = mean - spread, mean + spread
    for k in range(n):
        x[k] = v
        v = mean + phi * (v - mean) + q * w[k]
        if v > hi:
            v = 2 * hi - v
        if v < lo:
            v = 2 * lo - v
    return x


@dataclass
class Realisation:
    """Everything random about one run, as arrays indexed by step k (t = k dt)."""

    n: int
    dt: float
    current_ned: np.ndarray      # (n, 3) m/s
    noise: np.ndarray            # (n, 6) m, rad
    plant_params: RigidBodyParams
    eta0: np.ndarray             # (6,)
    f_ext_ned: np.ndarray        # (n, 3) N
    fault_t: np.ndarray          # (n_thr,) start time per thruster (inf = never)
    fault_cap: np.ndarray        # (n_thr,)
    known_faults: list = field(default_factory=list)
    speed: np.ndarray | None = None
    alpha_c: np.ndarray | None = None
    beta_c: np.ndarray | None = None
    # per ESC slot j (the command sent at step j * esc_every), its latency to the board's output, s
    slot_latency_s: np.ndarray | None = None


def slot_latencies(sc: Scenario, n: int, seed: int) -> np.ndarray:
    """The latency of every command on the wire (one per ESC slot of an n-step run): the fixed
    ``latency_s``, or with ``latency_p99_s`` a log-normal draw with that median and 99th
    percentile (sigma = ln(p99 / median) / 2.326), from its own generator so the current, the
    noise and the model draw of a seed stay what they were."""
    esc_every = max(1, int(round(sc.rate_hz / sc.esc_rate_hz)))
    n_slots = n // esc_every + 2
    med, p99 = sc.actuation_latency_s, sc.actuation_latency_p99_s
    if not p99 or med <= 0:
        return np.full(n_slots, med)
    sigma = np.log(p99 / med) / 2.3263478740408408
    return med * np.exp(sigma * np.random.default_rng([int(seed), 0xAC7]).standard_normal(n_slots))


def realise(sc: Scenario, nominal: RigidBodyParams, thruster_names, r0: np.ndarray,
            seed: int | None = None, duration_s: float | None = None,
            param_seed: int | None = None) -> Realisation:
    """Draw one run of a scenario.  The same (scenario, seed, param_seed) always gives the same
    arrays.  ``seed`` draws the current and the measurement noise; ``param_seed`` (default: the
    scenario's ``param_seed``) draws the model uncertainty from its own generator, so the same
    vehicle can meet many noise realisations and the same noise many vehicles.  With neither, the
    uncertainty comes from ``seed``'s generator after the noise, as it always did."""
    seed = sc.seed if seed is None else seed
    param_seed = sc.param_seed if param_seed is None else param_seed
    if param_seed is not None and (isinstance(param_seed, bool) or int(param_seed) != param_seed or param_seed < 0):
        raise ValueError(f"param_seed must be a non-negative integer, got {param_seed!r}")
    rng = np.random.default_rng(seed)
    dt = 1.0 / sc.rate_hz
    dur = sc.duration_s if duration_s is None else duration_s
    n = int(round(dur * sc.rate_hz))
    # current (eq. 9): V_c, alpha_c, beta_c
    V = _bounded_gauss_markov(rng, n, dt, sc.speed_mean, sc.speed_spread, sc.correlation_time_s)
    a = _bounded_gauss_markov(rng, n, dt, sc.angle_mean, sc.angle_spread, sc.correlation_time_s)
    b = _bounded_gauss_markov(rng, n, dt, sc.angle_mean, sc.angle_spread, sc.correlation_time_s)
    cur = np.stack([V * np.cos(a) * np.cos(b), V * np.sin(b), V * np.sin(a) * np.cos(b)], axis=1)
    # measurement noise: Gaussian, sigma = max/3, clipped at max
    noise = np.zeros((n, 6))
    for j, mx in ((slice(0, 3), sc.position_noise_max_m), (slice(3, 6), sc.attitude_noise_max_rad)):
        if mx > 0:
            noise[:, j] = np.clip(rng.standard_normal((n, 3)) * (mx / 3.0), -mx, mx)
    # model uncertainty of the simulated vehicle (the controllers and observer keep nominal)
    params = nominal
    if sc.paper_ac_sign is not None and sc.paper_ac_sign != nominal.paper_ac_sign:
        from dataclasses import replace
        params = replace(nominal, paper_ac_sign=bool(sc.paper_ac_sign))
    if sc.uncertainty > 0:
        f = sc.uncertainty
        prng = rng if param_seed is None else np.random.default_rng([int(param_seed), 0x5EED])
        params = params.scaled({k: prng.uniform(1 - f, 1 + f, size=np.shape(getattr(nominal, k)))
                                 for k in ("inertia_kg_m2", "added_mass", "linear_damping", "quadratic_damping")})
    t = np.arange(n) * dt
    fext = np.zeros((n, 3))
    for d in sc.disturbances:
        fext[(t >= d.t_start_s) & (t < d.t_end_s)] += d.force_ned_n
    names = list(thruster_names)
    fault_t = np.full(len(names), np.inf)
    fault_cap = np.ones(len(names))
    known = []
    for fl in sc.faults:
        if fl.thruster not in names:
            raise ConfigError(sc.path, "thruster_fault.thruster", fl.thruster, f"one of {names}")
        i = names.index(fl.thruster)
        fault_t[i], fault_cap[i] = fl.t_start_s, fl.capacity
        if fl.known_to_allocator:
            known.append((fl.t_start_s, i, fl.capacity))
    return Realisation(n, dt, cur, noise, params, np.asarray(r0, float) + sc.initial_error, fext,
                       fault_t, fault_cap, known, V, a, b, slot_latencies(sc, n, seed))
