"""The robust tuner on a Dask cluster started as separate processes (``dask scheduler`` and
``dask worker``), as a multi-machine cluster is: a tiny problem, two generations."""
import json
import subprocess
import sys

import pytest

from liva_fsw.app.engine import ProcessCluster


@pytest.mark.subprocess
@pytest.mark.e2e
def test_tune_runs_on_a_separate_scheduler_and_workers(tmp_path):
    with ProcessCluster(2, str(tmp_path / "dask")) as cl:
        workers = cl.wait_for_workers()
        assert len(workers) == 2
        out, summary = tmp_path / "g.toml", tmp_path / "s.json"
        p = subprocess.run([sys.executable, "-m", "liva_fsw", "tune", "--scenario", "worst-case", "--controller",
                            "hybrid", "--seeds", "101-102", "--param-seeds", "1001", "--duration", "2",
                            "--generations", "2", "--popsize", "4", "--no-report", "--scheduler", cl.address,
                            "--checkpoint", str(tmp_path / "ck.json"), "--summary", str(summary), "-o", str(out)],
                           capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-3000:]
        s = json.loads(summary.read_text())
        # every run went to the separate worker processes, both of them, none to a local process
        assert set(s["workers"]) == set(workers), (s["workers"], workers)
        assert s["runs"] == 2 + 2 * 4 * 2 and s["generations"] == 2
        assert s["J_best"] <= s["J_start"]
        text = out.read_text()
        assert "--scheduler" not in text and 'source = "liva-fsw tune --scenario worst-case' in text
        from liva_fsw.core.controllers import load_gains
        g = load_gains("hybrid", out)              # the written file is a valid gains file
        assert 0.02 <= g.window_position_s <= 1.0
        ck = json.loads((tmp_path / "ck.json").read_text())
        assert len(ck["generations"]) == 2 and ck["pending"] == {}
