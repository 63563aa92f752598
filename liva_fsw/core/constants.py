"""Physical constants and the names every floor shares: one definition each.

SI units; the source of each number beside it.  Everything that needs one of these imports it
from here (the drivers, their simulated twins, the bench tools and the application alike), so a
driver and the twin that speaks like it can never assume different water or gravity.

The lists of names (axes, controllers, trajectories, scenarios) live here rather than beside the
compiled code they name because this module imports nothing: the command line builds its
``choices`` from them at start-up without loading numba.
"""
from __future__ import annotations

#: Standard acceleration of gravity g_0 [m/s^2]: exact by definition (3rd CGPM, 1901; ISO 80000-3).
#: Also the size of one kilogram-force in newtons (1 kgf = g_0 N).
STANDARD_GRAVITY_M_S2 = 9.80665

#: Density of fresh water at 25 degC [kg/m^3] (pure water at 25 degC: 997.05 kg/m^3, CRC Handbook),
#: what the depth sensor's pressure is converted with unless a driver is told otherwise.  Sea water
#: is about 1025 kg/m^3.  (ArduSub's BARO_SPEC_GRAV = 1.0 means 1000 kg/m^3.)
FRESH_WATER_DENSITY_KG_M3 = 997.0

#: Standard atmosphere at sea level [Pa] (ISO 2533; exact by definition): the surface pressure a
#: depth sensor is referred to unless measured.
STANDARD_ATMOSPHERE_PA = 101325.0

#: The six degrees of freedom in the order of eta and nu: i in (x, y, z, Phi, Theta, Psi) of
#: eq. (20); positions in the NED frame, ZYX Euler angles (paper §2.1).
DOF_NAMES = ("x", "y", "z", "phi", "theta", "psi")

#: The controllers of paper §3 (the laws: :func:`liva_fsw.core.controllers.control_law`; a kind
#: needs a gains file per scenario, ``liva_fsw/data/gains/<scenario>/<kind>.toml``).
KINDS = ("pid", "ipid", "2dof", "hybrid")

#: The paper's references (§4.1 r1, §4.2 r2, :mod:`liva_fsw.core.trajectory`) and their
#: pool-sized versions (same x-y path and yaw, a climb the shipped pool's camera can follow): what
#: a scenario file's ``reference`` names.
REFERENCES = ("r1", "r2", "r1-pool", "r2-pool")

#: What a mission flies: a paper reference, a hold where the vehicle is, or a waypoint route
#: (:mod:`liva_fsw.core.waypoints`).
TRAJECTORIES = REFERENCES + ("hold", "waypoints")

#: The paper's scenarios, §4.1 and §4.2: each is a data file ``liva_fsw/data/scenarios/<name>.toml``
#: with tuned gains in ``liva_fsw/data/gains/<name>/`` (``--scenario all`` flies these; any other
#: scenario file flies the ``tracking`` gains, :func:`liva_fsw.core.controllers.gains_scenario`).
SCENARIOS = ("tracking", "worst-case")

#: The same two flown through the vehicle's realistic path (thruster dynamics, the board's rate and
#: latency, the sensors' rates, latencies and stamps): ``liva_fsw/data/scenarios/<name>.toml``,
#: their gains set named in the file (``gains = ...``).  ``liva-fsw sim --scenario all`` flies these
#: after the paper's; ``--scenario paper`` / ``vehicle`` one pair.
VEHICLE_SCENARIOS = ("vehicle-tracking", "vehicle-worst-case")

__all__ = ["STANDARD_GRAVITY_M_S2", "FRESH_WATER_DENSITY_KG_M3", "STANDARD_ATMOSPHERE_PA", "DOF_NAMES", "KINDS",
           "REFERENCES", "TRAJECTORIES", "SCENARIOS", "VEHICLE_SCENARIOS"]
