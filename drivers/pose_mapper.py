"""Camera pose mapper: the ``position`` driver ``camera`` (paper §2.4).

:class:`PoseMapper` is the ``PositionSource`` driver that runs the pose solver
(:mod:`liva_fsw.drivers.pose_solver` on a marker map, :mod:`liva_fsw.drivers.feature_map` on a
floor mosaic) on a frame source (:mod:`liva_fsw.drivers.frames`) in a worker thread, so the control
loop only ever reads the newest fix (``latest()``, which never blocks).
"""
from __future__ import annotations

import threading
import time
from collections import Counter
from pathlib import Path

from liva_fsw.core.config import Section, load_toml, unknown_key_error
from liva_fsw.core.ports import DriverError, PositionFix, PositionSource, options_section
from liva_fsw.drivers.camera_model import CameraModel, load_camera
from liva_fsw.drivers.frames import Frame, FrameSource, open_source, source_kinds
from liva_fsw.drivers.pool_map import PoolMap, load_map
from liva_fsw.drivers.pose_solver import MapperParams, MarkerPoseSolver, SolveResult


def load_any_map(path=None):
    """A marker map (``[map] kind = "aruco"``) or a floor mosaic (``kind = "mosaic"``)."""
    if path is not None and Section(load_toml(path), path).sub("map").raw("kind", "aruco") == "mosaic":
        from liva_fsw.drivers.feature_map import load_mosaic
        return load_mosaic(path)
    return load_map(path)


class PoseMapper(PositionSource):
    """The camera pose-mapper position source (role ``position``, name ``camera``).

    Options (the ``[position]`` table of the daemon config):

    * ``camera_file``, ``map_file`` -- paths (default: the shipped ``camera.toml``, ``pool_map.toml``)
    * ``source`` -- frame source table: ``{kind = "v4l2", device = "/dev/video0"}``, ``gstreamer``
      (``pipeline``), ``video``/``folder`` (``path``), or a plug-in kind such as the simulator's
      ``sim`` (needs ``true_pose``; see :mod:`liva_fsw.drivers.frames`)
    * the :class:`MapperParams` fields (``min_markers``, ``max_reproj_px``, ...)

    Keyword overrides for in-process use: ``source`` (a FrameSource), ``true_pose`` (callable
    t -> eta for the simulated camera), ``camera``, ``pool_map``.
    """

    def __init__(self, options: dict | None = None, *, clock=time.monotonic, source: FrameSource | None = None,
                 true_pose=None, camera: CameraModel | None = None, pool_map: PoolMap | None = None):
        super().__init__(options, clock=clock)
        o = self.options
        s = self.option_section()
        file = s.file
        allowed = {"driver", "name", "config_file", "camera_file", "map_file", "source"} | set(MapperParams.__dataclass_fields__)
        for key in o:
            if key not in allowed:
                raise unknown_key_error(file, s.prefix, key, o[key], allowed, s.error)
        s.use(*allowed)          # read below (MapperParams, the files; the frame source checks its own table)
        for key in ("camera_file", "map_file"):
            if key in o and not isinstance(o[key], (str, Path)):
                s.fail(key, o[key], "a file path")
        self.camera = camera or load_camera(o.get("camera_file"))
        self.pool_map = pool_map or load_any_map(o.get("map_file"))
        fp = {k: v for k, v in o.items() if k in MapperParams.__dataclass_fields__}
        self.params = MapperParams.from_options(fp, section=Section(fp, file, s.prefix, s.error))
        self.source = source if source is not None else self._make_source(o, file, true_pose, clock)
        if hasattr(self.pool_map, "image"):           # a floor mosaic: feature matching
            from liva_fsw.drivers.feature_map import FeatureMapSolver
            fm = {"max_reproj_px": 2.0, "ransac_px": 4.0, **fp}
            self.solver = FeatureMapSolver(self.camera, self.pool_map,
                                           MapperParams.from_options(fm, section=Section(fm, file, s.prefix, s.error)))
        else:
            self.solver = MarkerPoseSolver(self.camera, self.pool_map, self.params)
        self._fix: PositionFix | None = None
        self._reason: str | None = "no frame yet"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._stats_lock = threading.Lock()
        self._frames = 0
        self._fixes = 0
        self._reasons: Counter = Counter()
        self._proc_sum = 0.0
        self._proc_max = 0.0
        self._age_sum = 0.0
        self.error: BaseException | None = None

    def _make_source(self, o: dict, file, true_pose, clock) -> FrameSource:
        """The frame source of the ``source`` table (default: ``sim`` with a ``true_pose``, else
        ``v4l2``); a subclass that brings its own source overrides this."""
        s = options_section(o, self.role)
        spec = o.get("source", {"kind": "sim" if true_pose is not None else "v4l2"})
        if not isinstance(spec, dict):
            s.fail("source", spec, "a table with kind = " + "|".join(source_kinds()))
        return open_source(spec, file=file, camera=self.camera, pool_map=self.pool_map, true_pose=true_pose,
                           clock=clock, section=s.sub("source", spec))

    # -- life cycle ----------------------------------------------------------------------------
    def _open(self) -> None:
        try:
            self.source.open()
        except DriverError:
            raise
        except Exception as exc:      # noqa: BLE001 - a source that cannot start is a DriverError
            raise DriverError(f"camera pose mapper: cannot open the frame source: {exc}") from exc
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="pose-mapper", daemon=True)
        self._thread.start()

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.source.close()

    def _run(self) -> None:
        import cv2
        cv2.setNumThreads(1)
        while not self._stop.is_set():
            try:
                frame = self.source.read(0.5)
            except Exception as exc:  # noqa: BLE001 - the worker must not die silently
                self.error = exc
                self._reason = f"camera error: {exc}"
                self._stop.wait(0.5)
                continue
            if frame is None:
                if self.source.finished:
                    self._reason = "end of recording"
                    self._stop.wait(0.1)
                continue
            self._stand_aside()            # (the frame carries its capture time)
            self.process(frame)

    def process(self, frame: Frame) -> SolveResult:
        """Process one frame now (the worker's step; also usable in lock-step simulation)."""
        res = self.solver.solve(frame)
        with self._stats_lock:
            self._frames += 1
            self._proc_sum += res.detail["processing_s"]
            self._proc_max = max(self._proc_max, res.detail["processing_s"])
            self._age_sum += self.clock() - frame.t
            if res.fix is not None:
                self._fixes += 1
                self._fix = res.fix
            else:
                self._reasons[res.reason.split(":")[0]] += 1
            self._reason = res.reason
        return res

    # -- contract --------------------------------------------------------------------------------
    def latest(self) -> PositionFix | None:
        return self._fix

    def no_fix_reason(self) -> str | None:
        return self._reason

    def stats(self) -> dict:
        with self._stats_lock:
            n = max(self._frames, 1)
            return {"frames": self._frames, "fixes": self._fixes, "fix_share": self._fixes / n,
                    "no_fix_reasons": dict(self._reasons), "processing_mean_s": self._proc_sum / n,
                    "processing_max_s": self._proc_max, "fix_age_mean_s": self._age_sum / n}
