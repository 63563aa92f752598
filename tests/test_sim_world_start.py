"""Where the daemon's simulated world puts the vehicle when a mission starts."""
import numpy as np

from liva_fsw.core.vehicle import load_vehicle


def test_the_simulated_world_starts_at_the_missions_own_reference(tmp_path):
    """run --sim --trajectory r1-pool: the vehicle is placed at r1-pool(0) (z = -0.5 m), not at
    the scenario's r1(0)."""
    import dataclasses
    from liva_fsw.app.daemon.config import load_daemon_config
    from liva_fsw.core.config import data_path
    from liva_fsw.core.trajectory import reference
    from liva_fsw.sim.backend import SimBackend
    cfg = load_daemon_config(data_path("daemon_sim.toml"))
    for traj in ("r1", "r1-pool"):
        c = dataclasses.replace(cfg, mission=dataclasses.replace(cfg.mission, trajectory=traj))
        b = SimBackend(c)
        b.setup(load_vehicle(), mission_duration_s=5.0)
        try:
            assert np.allclose(b.world.rl.eta0, reference(traj).eval(0.0)[0]), traj
        finally:
            b.close()
    assert reference("r1-pool").eval(0.0)[0][2] != reference("r1").eval(0.0)[0][2]
