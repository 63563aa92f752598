"""Printable marker sheets of a pool map: one true-scale page per marker with its id, its place in
the pool and a 100 mm scale bar to check the print (:func:`sheet_figure`, :func:`write_sheets`).

Print at 100 % ("actual size"), check the scale bar, laminate, and lay every sheet where the map
file says -- the file is the truth the mapper localises against.  The map file itself (and the
floor-grid generator) is :mod:`liva_fsw.drivers.pool_map`; the command line is
``liva-fsw calib pool-map grid|sheets`` (``liva_fsw.app.cli.calib_pool_map``).
"""
from __future__ import annotations

from pathlib import Path

PAPERS_MM = {"A4": (210.0, 297.0), "A3": (297.0, 420.0), "A2": (420.0, 594.0)}

# the pool frame's axes as a person in the pool names them (NED: x north, y east, z down)
_AXIS_WORDS = ((0, "+x (north)", "-x (south)"), (1, "+y (east)", "-y (west)"), (2, "+z (down, the floor)", "-z (up, the surface)"))


def direction_words(v) -> str:
    """A pool-frame direction in words: its main axis (and the next one when it is far from
    pure), e.g. ``pool +x (north)``, ``pool -z (up, the surface)``."""
    import numpy as np
    v = np.asarray(v, dtype=float)
    v = v / max(float(np.linalg.norm(v)), 1e-12)
    order = np.argsort(-np.abs(v))
    words = []
    for k, i in enumerate(order[:2]):
        if k == 1 and abs(v[i]) < 0.3:
            break
        axis, pos, neg = _AXIS_WORDS[int(i)]
        words.append(pos if v[i] > 0 else neg)
    return "pool " + " and ".join(words)


def top_of_code(marker) -> str:
    """Where the top edge of the printed code points once the marker is laid as the map says:
    the marker frame's +y axis (OpenCV's: up the printed code) in the pool frame."""
    return direction_words(marker.R[:, 1])


def sheet_figure(pool_map, marker, paper: str | None = None):
    """A matplotlib figure of one marker at true scale (1 axis unit = 1 mm on the paper)."""
    import cv2
    from matplotlib.figure import Figure
    side_mm = marker.side * 1000.0
    d = pool_map.aruco_dictionary()
    cells = d.markerSize + 2
    img = cv2.aruco.generateImageMarker(d, marker.id, cells, borderBits=1)
    need = (side_mm + 2 * side_mm / cells + 30.0, side_mm + 2 * side_mm / cells + 60.0)
    if paper is None:
        paper = next((k for k, (w, h) in PAPERS_MM.items() if w >= need[0] and h >= need[1]), None)
    w_mm, h_mm = PAPERS_MM[paper] if paper else (need[0] + 20.0, need[1] + 20.0)
    fig = Figure(figsize=(w_mm / 25.4, h_mm / 25.4))
    ax = fig.add_axes([0, 0, 1, 1])
    ax.set_xlim(0, w_mm)
    ax.set_ylim(0, h_mm)
    ax.axis("off")
    x0 = (w_mm - side_mm) / 2
    y0 = h_mm - 25.0 - side_mm
    ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest",
              extent=(x0, x0 + side_mm, y0, y0 + side_mm))
    face = pool_map.pool.face_of(marker) or "custom pose"
    pos = ", ".join(f"{v:+.3f}" for v in marker.position)
    ax.text(w_mm / 2, h_mm - 12.0, f"{pool_map.dictionary}  id {marker.id}  side {side_mm:g} mm",
            ha="center", va="center", fontsize=14)
    ax.text(w_mm / 2, y0 - 10.0, f"{face}: centre at ({pos}) m, pool frame (NED).  Top of the code toward "
            + top_of_code(marker), ha="center", va="center", fontsize=8)
    ax.plot([x0, x0 + 100.0], [y0 - 25.0, y0 - 25.0], color="k", lw=1.5)
    for x in (x0, x0 + 100.0):
        ax.plot([x, x], [y0 - 28.0, y0 - 22.0], color="k", lw=1.0)
    ax.text(x0 + 50.0, y0 - 32.0, "100 mm: print at 100 % and check", ha="center", va="top", fontsize=7)
    return fig, paper or f"{w_mm:.0f}x{h_mm:.0f}mm"


def write_sheets(pool_map, ids, out_dir: str | Path, *, paper: str | None = None, dpi: float = 300.0,
                 pdf: bool = False) -> set[str]:
    """``marker_NNNN.png`` per id in ``out_dir`` (made if missing), and all of them in
    ``markers.pdf`` with ``pdf``.  Returns the paper sizes used."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    book = None
    if pdf:
        from matplotlib.backends.backend_pdf import PdfPages
        book = PdfPages(out / "markers.pdf")
    papers = set()
    for mid in ids:
        fig, used = sheet_figure(pool_map, pool_map.markers[mid], paper)
        papers.add(used)
        fig.savefig(out / f"marker_{mid:04d}.png", dpi=dpi)
        if book is not None:
            book.savefig(fig)
    if book is not None:
        book.close()
    return papers
