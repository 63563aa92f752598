"""Many closed-loop runs at once on a Dask cluster: the engine of ``liva-fsw tune`` and
``liva-fsw sim --seeds``.

A run is a small, self-contained dict (:func:`run_spec`): the scenario file's TEXT (so a worker on
another machine needs only liva-fsw installed, not our files), the controller, the gains file's
text, the noise seed and the model-parameter seed, the duration and an optional reference
override.  :func:`run_case` flies it (``liva_fsw.sim.runner.simulate``) on a worker and returns
plain numbers: the paper's metrics, the PWM chatter figure, the peak position error, the status,
the simulated and wall seconds and the worker that ran it.

Why Dask (``distributed``): whole simulations are seconds long, so the scheduling overhead is
nothing, and the same code runs on an embedded ``LocalCluster`` (the default: one
single-threaded worker process per core) and on a multi-machine cluster started with
``dask scheduler`` / ``dask worker`` (``--scheduler tcp://host:8786``); ``as_completed`` gives
progress and lets a caller checkpoint while runs are still coming in.  A process pool would do
the first, not the second.

Seeds: ``parse_seeds("1-20")``, ``"101-108,120"``.  Tuning seeds and reporting seeds are kept
disjoint by the callers (:func:`check_disjoint`).
"""
from __future__ import annotations

import hashlib
import logging
import os
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

#: A run whose position error exceeds this is stopped (diverged) and reported as such.
DIVERGE_M = 5.0


# ---------------------------------------------------------------------------------------------
# seeds

def parse_seeds(text: str, what: str = "--seeds") -> list[int]:
    """``"1-20"``, ``"3"``, ``"1-5,9,11-12"`` -> sorted unique seeds; ValueError names the bad part."""
    import re
    out: set[int] = set()
    if not str(text).strip():
        raise ValueError(f"{what}: empty seed list")
    for part in str(text).split(","):
        p = part.strip()
        m = re.fullmatch(r"(\d+)\s*-\s*(\d+)", p)
        if m and int(m.group(2)) >= int(m.group(1)) and int(m.group(2)) - int(m.group(1)) <= 100000:
            out.update(range(int(m.group(1)), int(m.group(2)) + 1))
        elif re.fullmatch(r"\d+", p):
            out.add(int(p))
        else:
            raise ValueError(f"{what}: {p!r} is not a seed (a non-negative integer) or a range like 1-20 "
                             f"(in {text!r})")
    return sorted(out)


def format_seeds(seeds) -> str:
    """The compact form of a seed list: [1, 2, 3, 7] -> "1-3,7"."""
    s = sorted(set(int(x) for x in seeds))
    parts, i = [], 0
    while i < len(s):
        j = i
        while j + 1 < len(s) and s[j + 1] == s[j] + 1:
            j += 1
        parts.append(f"{s[i]}" if i == j else f"{s[i]}-{s[j]}")
        i = j + 1
    return ",".join(parts)


def check_disjoint(tune_seeds, report_seeds) -> None:
    """Tuning on a seed you report on would report the fit, not the controller: refuse it."""
    both = sorted(set(tune_seeds) & set(report_seeds))
    if both:
        raise ValueError(f"tuning seeds and report seeds overlap on {format_seeds(both)}: results must come "
                         "from seeds the gains were not tuned on (e.g. tune on 101-108, report on 1-20)")


# ---------------------------------------------------------------------------------------------
# one run

def scenario_text(name_or_path: str) -> tuple[str, str]:
    """(scenario name, the scenario file's text) for a shipped name or a .toml path."""
    from liva_fsw.sim.scenarios import load_scenario
    sc = load_scenario(name_or_path)          # validates, and resolves a name to its file
    return sc.name, Path(sc.path).read_text()


def run_spec(*, scenario: tuple[str, str], controller: str, gains_toml: str, seed: int,
             param_seed: int | None = None, duration_s: float | None = None, reference: str | None = None,
             uncertainty: float | None = None, vehicle: str | None = None, tag=None,
             thrust_model: bool | None = None) -> dict:
    """One run as a plain dict that pickles small and means the same on any worker."""
    return {"scenario": scenario, "controller": controller, "gains": gains_toml, "seed": int(seed),
            "param_seed": None if param_seed is None else int(param_seed), "duration_s": duration_s,
            "reference": reference, "uncertainty": uncertainty, "vehicle": vehicle, "tag": tag,
            "thrust_model": thrust_model}


_CACHE: dict = {}


def _cached_file(kind: str, text: str) -> str:
    """A worker-local file holding ``text`` (scenario or gains), written once per distinct text."""
    key = (kind, hashlib.sha256(text.encode()).hexdigest())
    if key not in _CACHE:
        d = _CACHE.setdefault("dir", tempfile.mkdtemp(prefix="liva-engine-"))
        p = os.path.join(d, f"{kind}-{key[1][:16]}.toml")
        with open(p, "w") as fh:
            fh.write(text)
        _CACHE[key] = p
    return _CACHE[key]


def _vehicle(path):
    key = ("vehicle", path)
    if key not in _CACHE:
        from liva_fsw.core.vehicle import load_vehicle
        _CACHE[key] = load_vehicle(path)
    return _CACHE[key]


def pwm_rails(vehicle) -> tuple[np.ndarray, np.ndarray]:
    """Per thruster the most extreme PWM the controllers can command: the calibration's PWM for
    the allocator's thrust limits (-F_maxb, F_maxf, eq. 22), inside the ESC range.  "At a limit"
    in the chatter figure means at one of these (a bang-bang allocation sits there, not at the ESC's
    1100/1900 us when the table reaches 40 N before them)."""
    tm, al = vehicle.thrusters, vehicle.allocator
    lo = np.clip(tm.force_to_pwm(-np.asarray(al.F_maxb, float)), tm.pwm_min_us, tm.pwm_max_us)
    hi = np.clip(tm.force_to_pwm(np.asarray(al.F_maxf, float)), tm.pwm_min_us, tm.pwm_max_us)
    return lo, hi


def figures(r, sc, vehicle) -> dict:
    """The numbers every result reports for one run ``r`` (a ``RunResult``): the paper's metrics,
    the PWM chatter figure of what went on the wire (``liva_fsw.core.metrics.pwm_chatter`` over
    the ESC slots), the peak position error, status and times."""
    from liva_fsw.core import metrics as M
    out = {"status": r.status, "seed": r.seed, "simulated_s": round(r.n * r.dt, 6), "wall_s": round(r.wall_s, 4)}
    if r.n > 1:
        out.update(r.metrics)
        esc_every = max(1, int(round(sc.rate_hz / sc.esc_rate_hz)))
        tw, pw = M.wire_samples(r.t, r.log["pwm"], esc_every)
        lo, hi = pwm_rails(vehicle)
        if len(tw) > 1:
            out["chatter"] = M.pwm_chatter(tw, pw, lo, hi, vehicle.thruster_names)
        out["peak_position_error_m"] = float(np.max(np.abs(M.tracking_error(r.log["eta"], r.log["ref"])[:, :3])))
    return out


def run_case(spec: dict) -> dict:
    """Fly one run spec (on a worker); returns :func:`figures` plus the spec's seeds, tag and the
    worker's address.  Never raises for a bad run: an exception becomes ``status = "error: ..."``."""
    t0 = time.perf_counter()
    out = {"tag": spec.get("tag"), "seed": spec["seed"], "param_seed": spec.get("param_seed"),
           "worker": _worker_name()}
    try:
        from liva_fsw.core.controllers import load_gains
        from liva_fsw.sim.runner import simulate
        from liva_fsw.sim.scenarios import load_scenario
        name, text = spec["scenario"]
        sc = load_scenario(_cached_file("scenario", text))
        kw = {}
        if spec.get("param_seed") is not None:
            kw["param_seed"] = int(spec["param_seed"])
        if spec.get("reference"):
            kw["reference"] = spec["reference"]
        if spec.get("uncertainty") is not None:
            kw["uncertainty"] = float(spec["uncertainty"])
        if spec.get("thrust_model") is not None:
            kw["thrust_model"] = bool(spec["thrust_model"])
        if kw:
            sc = sc.with_(**kw)
        vehicle = _vehicle(spec.get("vehicle"))
        gains = load_gains(spec["controller"], _cached_file("gains", spec["gains"]))
        r = simulate(sc, spec["controller"], seed=spec["seed"], duration_s=spec.get("duration_s"), gains=gains,
                     vehicle=vehicle, diverge_m=DIVERGE_M)
        out.update(figures(r, sc, vehicle))
        out["duration_s"] = float(spec.get("duration_s") or sc.duration_s)
    except Exception as exc:                        # reported, never a dead worker
        out.update(status=f"error: {type(exc).__name__}: {exc}", simulated_s=0.0)
    out["seed"], out["param_seed"] = spec["seed"], spec.get("param_seed")
    out["task_wall_s"] = round(time.perf_counter() - t0, 4)
    return out


def _worker_name() -> str:
    try:
        from distributed import get_worker
        return get_worker().address
    except (ImportError, ValueError):
        return f"local-{os.getpid()}"


# ---------------------------------------------------------------------------------------------
# the cluster

@contextmanager
def cluster(scheduler: str | None = None, workers: int | None = None, quiet: bool = False):
    """A Dask client: on the cluster at ``scheduler`` (an address like tcp://10.0.0.5:8786, or a
    scheduler file's path), or on an embedded LocalCluster with ``workers`` single-threaded worker
    processes (default: the machine's cores, at most 2 here)."""
    from distributed import Client, LocalCluster
    logging.getLogger("distributed").setLevel(logging.ERROR)
    if scheduler:
        client = (Client(scheduler_file=scheduler, timeout="20s") if os.path.isfile(scheduler)
                  else Client(scheduler, timeout="20s"))
        try:
            if not quiet:
                n = len(client.scheduler_info().get("workers", {}))
                print(f"[engine] scheduler {client.scheduler.address}: {n} workers", file=sys.stderr, flush=True)
            yield client
        finally:
            client.close()
        return
    n = int(workers or min(2, os.cpu_count() or 1))
    # CRITICAL: a worker whose heartbeat meets the scheduler already closed at shutdown logs a
    # traceback at ERROR on a loaded machine; a run's own failure comes back through its future
    # (run_case reports it as the run's status), so nothing the user needs is lost
    lc = LocalCluster(n_workers=max(1, n), threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.CRITICAL)
    client = Client(lc)
    try:
        if not quiet:
            print(f"[engine] local cluster: {n} worker processes", file=sys.stderr, flush=True)
        yield client
    finally:
        client.close()
        lc.close()


def run_many(client, specs: list[dict], *, on_result=None, progress=None, progress_every_s: float = 10.0) -> list[dict]:
    """Fly every spec on the cluster; results in the order of ``specs``.  ``on_result(i, res)`` is
    called as each one arrives (checkpointing); ``progress(done, total, elapsed_s)`` at most every
    ``progress_every_s`` and at the end."""
    from distributed import as_completed
    if not specs:
        return []
    futs = [client.submit(run_case, s, pure=False) for s in specs]
    index = {f.key: i for i, f in enumerate(futs)}
    out: list = [None] * len(specs)
    t0 = time.perf_counter()
    last = t0
    done = 0
    for fut in as_completed(futs):
        i = index[fut.key]
        try:
            res = fut.result()
        except Exception as exc:            # a lost worker: the run is reported failed, not lost silently
            res = {"tag": specs[i].get("tag"), "seed": specs[i]["seed"], "param_seed": specs[i].get("param_seed"),
                   "status": f"error: {type(exc).__name__}: {exc}", "simulated_s": 0.0, "worker": "?"}
        out[i] = res
        done += 1
        if on_result is not None:
            on_result(i, res)
        now = time.perf_counter()
        if progress is not None and (now - last >= progress_every_s or done == len(specs)):
            progress(done, len(specs), now - t0)
            last = now
    return out


# ---------------------------------------------------------------------------------------------
# a cluster of separate processes (the benchmark's "2-worker cluster", and how to start one)

class ProcessCluster:
    """``dask scheduler`` and ``dask worker`` started as separate processes on this machine, the
    way a multi-machine cluster is started (there: the worker line on each machine, pointed at the
    scheduler's address).  ``address`` once :meth:`start` returned; :meth:`stop` ends exactly the
    processes it started."""

    def __init__(self, n_workers: int = 2, directory: str | None = None):
        self.n_workers = int(n_workers)
        self.dir = directory or tempfile.mkdtemp(prefix="liva-dask-")
        os.makedirs(self.dir, exist_ok=True)
        self.scheduler_file = os.path.join(self.dir, "scheduler.json")
        self.procs: list = []
        self.address: str | None = None

    def start(self, timeout_s: float = 60.0) -> "ProcessCluster":
        import json as _json
        import subprocess
        logs = [open(os.path.join(self.dir, f"{n}.log"), "w") for n in ("scheduler", "workers")]
        self._logs = logs
        self.procs.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--scheduler-file", self.scheduler_file], stdout=logs[0], stderr=subprocess.STDOUT))
        end = time.monotonic() + timeout_s
        while not os.path.exists(self.scheduler_file):
            if self.procs[0].poll() is not None or time.monotonic() > end:
                self.stop()
                raise RuntimeError(f"dask scheduler did not start (see {logs[0].name})")
            time.sleep(0.05)
        while True:                                   # the file is written, then filled
            try:
                self.address = _json.loads(Path(self.scheduler_file).read_text())["address"]
                break
            except (ValueError, KeyError):
                if time.monotonic() > end:
                    raise RuntimeError("dask scheduler wrote no address") from None
                time.sleep(0.05)
        self.procs.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "worker", self.address, "--nworkers", str(self.n_workers),
             "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"], stdout=logs[1], stderr=subprocess.STDOUT))
        return self

    def wait_for_workers(self, timeout_s: float = 120.0) -> list[str]:
        """Block until the scheduler knows ``n_workers`` workers; their addresses."""
        from distributed import Client
        with Client(self.address, timeout="20s") as c:
            c.wait_for_workers(self.n_workers, timeout=timeout_s)
            return sorted(c.scheduler_info()["workers"])

    def stop(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
        for p in reversed(self.procs):
            try:
                p.wait(timeout=20)
            except Exception:
                p.kill()
                p.wait()
        for fh in getattr(self, "_logs", []):
            fh.close()
        self.procs = []

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
