"""A PNG of each scene channel of a typed flight log, drawn from the log's own messages
(Foxglove's SceneUpdate, FrameTransforms, CompressedImage and ImageAnnotations, decoded with their
protobuf schemas), so what is drawn is what Foxglove shows: ``liva-fsw log plot``.

* ``scene_pool.png``            /liva/scene/pool: the pool box and the markers (3-D and top view)
* ``scene_reference_path.png``  /liva/scene/reference_path over the pool outline (top and side)
* ``scene_flown_path.png``      /liva/scene/flown_path: estimated (and true) path segments, with the reference
* ``scene_tf.png``              /tf: the vehicle frames' positions against time, and their track
* ``camera.png``                /liva/camera/image with /liva/camera/annotations, a few frames over the flight
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from liva_fsw.app.log.reader import Flight, decode_raw
from liva_fsw.app.plots import _plt


def _q_to_R(q) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    n = x * x + y * y + z * z + w * w
    if n < 1e-12:
        return np.eye(3)
    s = 2.0 / n
    return np.array([[1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
                     [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
                     [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)]])


def _scene_state(msgs) -> dict:
    """Entities in force after a sequence of SceneUpdates (deletions applied): id -> entity."""
    ents: dict = {}
    for _t, m in msgs:
        for d in m.deletions:
            if int(d.type) == 1:          # ALL
                ents.clear()
            else:
                ents.pop(d.id, None)
        for e in m.entities:
            ents[e.id] = e
    return ents


def _lines(ent):
    """(n, 3) polylines of an entity's line primitives."""
    out = []
    for ln in ent.lines:
        p = np.array([[q.x, q.y, q.z] for q in ln.points])
        if len(p) == 0:
            continue
        if int(ln.type) == 2:             # LINE_LIST: pairs
            out += [p[i:i + 2] for i in range(0, len(p) - 1, 2)]
        elif int(ln.type) == 1:           # LINE_LOOP
            out.append(np.vstack([p, p[:1]]))
        else:
            out.append(p)
    return out


def _color(c, default="k"):
    return (c.r, c.g, c.b, max(c.a, 0.15)) if c is not None and (c.r or c.g or c.b or c.a) else default


def _cube_face(cube) -> np.ndarray:
    """The four corners of a cube's x-y face (its thin markers are drawn as squares)."""
    R = _q_to_R(cube.pose.orientation)
    c = np.array([cube.pose.position.x, cube.pose.position.y, cube.pose.position.z])
    hx, hy = cube.size.x / 2, cube.size.y / 2
    loc = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0], [-hx, -hy, 0]])
    return c + loc @ R.T


def _pool_outline(ax, ents, dims=(0, 1)):
    e = ents.get("pool")
    if e is None:
        return
    for seg in _lines(e):
        ax.plot(seg[:, dims[0]], seg[:, dims[1]], color=(0.3, 0.6, 1.0, 0.6), lw=0.8)


def _axes_labels(ax, dims):
    names = {0: "x (north) [m]", 1: "y (east) [m]", 2: "z (down) [m]"}
    ax.set_xlabel(names[dims[0]])
    ax.set_ylabel(names[dims[1]])


def render_pool(fl: Flight, path: Path) -> Path | None:
    msgs = decode_raw(fl, "/liva/scene/pool") if "/liva/scene/pool" in fl.raw else []
    if not msgs:
        return None
    ents = _scene_state(msgs)
    plt = _plt()
    fig = plt.figure(figsize=(13, 6))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    n_markers = 0
    for e in ents.values():
        for seg in _lines(e):
            ax3.plot(seg[:, 0], seg[:, 1], seg[:, 2], color=(0.3, 0.6, 1.0), lw=0.8)
            ax2.plot(seg[:, 1], seg[:, 0], color=(0.3, 0.6, 1.0), lw=0.8)
        for cube in e.cubes:
            if cube.size.z > 0.01:            # the water volume, the floor slab: their outline is the edges
                continue
            f = _cube_face(cube)
            if e.id == "markers" and cube.color.r < 0.5:
                n_markers += 1
                ax3.plot(f[:, 0], f[:, 1], f[:, 2], color="k", lw=0.6)
                ax2.fill(f[:, 1], f[:, 0], color="k")
        step = max(1, len(e.texts) // 150)    # a readable share of the ids
        for tx in e.texts[::step]:
            p = tx.pose.position
            ax2.text(p.y, p.x, tx.text, fontsize=4, color="darkorange", ha="center", va="center")
    ax3.invert_zaxis()
    ax3.set_xlabel("x (north) [m]")
    ax3.set_ylabel("y (east) [m]")
    ax3.set_zlabel("z (down) [m]")
    ax3.set_title("/liva/scene/pool (3-D, frame pool_ned)")
    _axes_labels(ax2, (1, 0))
    ax2.set_aspect("equal")
    ax2.set_title(f"top view (north up, east right): {n_markers} markers")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def render_paths(fl: Flight, topic: str, path: Path, title: str) -> Path | None:
    msgs = decode_raw(fl, topic) if topic in fl.raw else []
    if not msgs:
        return None
    ents = _scene_state(msgs)
    pool = _scene_state(decode_raw(fl, "/liva/scene/pool")) if "/liva/scene/pool" in fl.raw else {}
    ref = _scene_state(decode_raw(fl, "/liva/scene/reference_path")) if (
        topic != "/liva/scene/reference_path" and "/liva/scene/reference_path" in fl.raw) else {}
    plt = _plt()
    fig, axs = plt.subplots(1, 2, figsize=(13, 6))
    for ax, dims in zip(axs, ((1, 0), (0, 2))):
        _pool_outline(ax, pool, dims)
        for e in ref.values():
            for seg in _lines(e):
                ax.plot(seg[:, dims[0]], seg[:, dims[1]], "k--", lw=1.0, label="reference" if ax is axs[0] else None)
        labelled = set()
        for ident in sorted(ents):
            e = ents[ident]
            kind = ident.split("-")[0]
            for ln, seg in zip(e.lines, _lines(e)):
                lab = {"flown": "flown (estimate)", "true": "true (simulated)", "reference": "reference"}.get(kind, kind)
                ax.plot(seg[:, dims[0]], seg[:, dims[1]], color=_color(ln.color), lw=1.4,
                        label=lab if kind not in labelled else None)
                labelled.add(kind)
        _axes_labels(ax, dims)
        if dims == (0, 2):
            ax.invert_yaxis()
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axs[0].set_title("top view (east to the right, north up)")
    axs[1].set_title("side view (north to the right, down is down)")
    axs[0].legend(fontsize=8)
    fig.suptitle(f"{topic}: {title}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def render_tf(fl: Flight, path: Path) -> Path | None:
    msgs = decode_raw(fl, "/tf") if "/tf" in fl.raw else []
    if not msgs:
        return None
    tracks: dict = {}
    for t, m in msgs:
        for tf in m.transforms:
            if tf.parent_frame_id == "pool_ned":
                tracks.setdefault(tf.child_frame_id, []).append((t, tf.translation.x, tf.translation.y, tf.translation.z))
    if not tracks:
        return None
    plt = _plt()
    fig = plt.figure(figsize=(13, 7))
    gs = fig.add_gridspec(3, 2)
    axt = fig.add_subplot(gs[:, 1])
    for k, name in enumerate(("x [m]", "y [m]", "z (down) [m]")):
        ax = fig.add_subplot(gs[k, 0])
        for child, tr in sorted(tracks.items()):
            a = np.array(tr)
            ax.plot(a[:, 0], a[:, k + 1], lw=0.9, label=child)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize=8)
    ax.set_xlabel("t [s] (daemon clock)")
    for child, tr in sorted(tracks.items()):
        a = np.array(tr)
        axt.plot(a[:, 2], a[:, 1], lw=1.0, label=child)
    axt.set_xlabel("y (east) [m]")
    axt.set_ylabel("x (north) [m]")
    axt.set_aspect("equal", adjustable="datalim")
    axt.grid(alpha=0.3)
    axt.set_title("track of each frame in pool_ned")
    fig.suptitle(f"/tf: frames {', '.join(sorted(tracks))} ({len(msgs)} messages)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def render_camera(fl: Flight, path: Path, n: int = 6) -> Path | None:
    if "/liva/camera/image" not in fl.raw:
        return None
    import cv2
    imgs = decode_raw(fl, "/liva/camera/image")
    if not imgs:
        return None
    ann = {round(t, 6): m for t, m in decode_raw(fl, "/liva/camera/annotations")} if "/liva/camera/annotations" in fl.raw else {}
    pick = np.unique(np.linspace(0, len(imgs) - 1, min(n, len(imgs))).round().astype(int))
    plt = _plt()
    cols = min(3, len(pick))
    rows = int(np.ceil(len(pick) / cols))
    fig, axs = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.2 * rows), squeeze=False)
    for ax in axs.ravel():
        ax.axis("off")
    for ax, k in zip(axs.ravel(), pick):
        t, m = imgs[k]
        img = cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            continue
        ax.imshow(img if img.ndim == 3 else img, cmap="gray" if img.ndim == 2 else None, vmin=0, vmax=255)
        a = ann.get(round(t, 6))
        if a is not None:
            for p in a.points:
                q = np.array([[v.x, v.y] for v in p.points])
                if len(q):
                    q = np.vstack([q, q[:1]])
                    ax.plot(q[:, 0], q[:, 1], color=_color(p.outline_color), lw=1.2)
            for tx in a.texts:
                ax.text(tx.position.x, tx.position.y, tx.text, color=_color(tx.text_color), fontsize=6,
                        va="bottom", bbox={"facecolor": "black", "alpha": 0.5, "pad": 1, "lw": 0})
        ax.set_title(f"t = {t:.2f} s", fontsize=9)
    fig.suptitle(f"/liva/camera/image + /liva/camera/annotations ({len(imgs)} frames logged)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def render_all(fl: Flight, out: Path) -> list[Path]:
    out = Path(out)
    done = [render_pool(fl, out / "scene_pool.png"),
            render_paths(fl, "/liva/scene/reference_path", out / "scene_reference_path.png", "the mission's reference"),
            render_paths(fl, "/liva/scene/flown_path", out / "scene_flown_path.png", "the path flown"),
            render_tf(fl, out / "scene_tf.png"),
            render_camera(fl, out / "camera.png")]
    return [p for p in done if p is not None]
