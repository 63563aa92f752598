"""Figures 9-12 of the paper from logged arrays (matplotlib, Agg backend, PNG files).

Each function takes plain arrays so the simulator (``liva-fsw sim --plot``) and the flight log
(``liva-fsw log plot``) draw the same figures.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from liva_fsw.core.constants import DOF_NAMES

AXIS_LABELS = tuple(f"{a} [{u}]" for a, u in zip(DOF_NAMES, ("m", "m", "m", "rad", "rad", "rad")))
AXIS_LABELS_DEG = tuple(f"{a} [{u}]" for a, u in zip(DOF_NAMES, ("m", "m", "m", "deg", "deg", "deg")))


def _axis_scale(degrees: bool) -> tuple[np.ndarray, tuple[str, ...]]:
    """Per-axis factor and labels: SI (rad), or angles in degrees."""
    if not degrees:
        return np.ones(6), AXIS_LABELS
    return np.array([1.0, 1.0, 1.0] + [180.0 / np.pi] * 3), AXIS_LABELS_DEG


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_paths(runs: dict, ref: np.ndarray, path: Path, title: str) -> Path:
    """Figure 9/11: 3-D path of each controller against the reference.  runs: name -> eta (n, 6)."""
    plt = _plt()
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], "k--", lw=2, label="reference")
    for name, eta in runs.items():
        ax.plot(eta[:, 0], eta[:, 1], eta[:, 2], lw=1, label=name)
    ax.set_xlabel("x (north) [m]")
    ax.set_ylabel("y (east) [m]")
    ax.set_zlabel("z (down) [m]")
    ax.invert_zaxis()
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_errors(t: np.ndarray, runs: dict, path: Path, title: str, *, degrees: bool = False) -> Path:
    """Figure 10/12 (e-h): tracking error per axis.  runs: name -> e_real (n, 6); ``degrees``:
    angle errors in degrees."""
    plt = _plt()
    k, labels = _axis_scale(degrees)
    fig, axs = plt.subplots(6, 1, figsize=(9, 11), sharex=True)
    for name, e in runs.items():
        for j in range(6):
            axs[j].plot(t, e[:, j] * k[j], lw=0.8, label=name)
    for j in range(6):
        axs[j].set_ylabel("e " + labels[j], fontsize=8)
        axs[j].grid(alpha=0.3)
    axs[0].legend(fontsize=8, ncol=4)
    axs[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_pwm(t: np.ndarray, pwm: np.ndarray, thruster_names, path: Path, title: str) -> Path:
    """Figure 10/12 (a-d): PWM command per thruster for one controller."""
    return plot_inputs(t, pwm, thruster_names, path, title)


def plot_inputs(t: np.ndarray, u: np.ndarray, thruster_names, path: Path, title: str, *,
                label: str = "{} [us]", ylim: tuple[float, float] | None = None) -> Path:
    """Figure 10/12 (a-d): one input per thruster (PWM [us], or thrust / K_T with
    ``label="u_{}"``, ``ylim=(-1.1, 1.1)``)."""
    plt = _plt()
    fig, axs = plt.subplots(len(thruster_names), 1, figsize=(9, 9), sharex=True)
    for i, nm in enumerate(thruster_names):
        axs[i].plot(t, u[:, i], lw=0.6)
        axs[i].set_ylabel(label.format(nm), fontsize=8)
        if ylim is not None:
            axs[i].set_ylim(*ylim)
        axs[i].grid(alpha=0.3)
    axs[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_axes(t: np.ndarray, ref: np.ndarray, eta: np.ndarray, path: Path, title: str, *,
              degrees: bool = True) -> Path:
    """Reference and state per axis (the curves of Figures 9/11 against time; angles in degrees
    unless ``degrees=False``)."""
    plt = _plt()
    k, labels = _axis_scale(degrees)
    fig, axs = plt.subplots(6, 1, figsize=(9, 11), sharex=True)
    for j in range(6):
        axs[j].plot(t, ref[:, j] * k[j], "k--", lw=0.8, label="r")
        axs[j].plot(t, eta[:, j] * k[j], lw=0.8, label="eta")
        axs[j].set_ylabel(labels[j], fontsize=8)
        axs[j].grid(alpha=0.3)
    axs[0].legend(loc="upper right", fontsize=8)
    axs[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def decimate(n: int, max_points: int = 5000) -> slice:
    return slice(None, None, max(1, n // max_points))


def plot_pwm_chatter(t: np.ndarray, pwm: np.ndarray, thruster_names, chatter: dict, path: Path, title: str, *,
                     rails: tuple | None = None, zoom_s: float = 1.0) -> Path:
    """The PWM chatter figure of one run: per thruster the PWM over the whole run (left, with the
    rails it can be driven to dashed) and over the ``zoom_s`` window where the PWM moved most
    (right, every sample), each row labelled with its total variation per second and its share of
    time at a rail (``chatter``: :func:`liva_fsw.core.metrics.pwm_chatter`)."""
    plt = _plt()
    t = np.asarray(t, float)
    pwm = np.asarray(pwm, float)
    n = len(thruster_names)
    # the busiest window: largest sum of |dPWM| over zoom_s
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    w = max(2, int(round(zoom_s / dt)))
    tv = np.concatenate([[0.0], np.sum(np.abs(np.diff(pwm, axis=0)), axis=1)])
    k0 = 0
    if len(t) > w:
        cs = np.cumsum(tv)
        k0 = int(np.argmax(cs[w:] - cs[:-w]))
    zs = slice(k0, min(len(t), k0 + w))
    sl = decimate(len(t))
    fig, axs = plt.subplots(n, 2, figsize=(12, 1.5 * n + 1.5), sharex="col", squeeze=False,
                            gridspec_kw={"width_ratios": [3, 1]})
    for i, nm in enumerate(thruster_names):
        for col, s in ((0, sl), (1, zs)):
            ax = axs[i, col]
            ax.plot(t[s], pwm[s, i], lw=0.5 if col == 0 else 0.8, drawstyle="steps-post")
            if rails is not None:
                for r in (rails[0][i], rails[1][i]):
                    ax.axhline(r, color="k", ls="--", lw=0.6)
            ax.grid(alpha=0.3)
        axs[i, 0].set_ylabel(f"{nm} [us]", fontsize=8)
        axs[i, 0].set_title(f"{nm}: TV {chatter['tv_us_per_s'][nm]:.4g} us/s, at a rail "
                            f"{100 * chatter['at_limit_share'][nm]:.3g} % of the time", fontsize=8, loc="left")
    axs[-1, 0].set_xlabel("t [s]")
    axs[-1, 1].set_xlabel(f"t [s] (the busiest {zoom_s:g} s)")
    fig.suptitle(f"{title}: mean TV {chatter['tv_us_per_s_mean']:.4g} us/s "
                 f"({chatter['full_swings_per_s']:.3g} rail-to-rail swings per second and thruster)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
