"""Figures of the error analysis, as matplotlib Figures (Agg canvas, no pyplot state).

Each function takes arrays or the tables of analysis.residuals / analysis.attribution and
returns a ``matplotlib.figure.Figure``; the caller saves it (``fig.savefig(path)``), so
nothing here touches files.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from robots.error_model import ARCSEC

from analysis.residuals import SourceFit, binned_by_joint, binned_joint_errors

MM = 1e3


def _grid(n: int, width: float = 4.0, height: float = 3.0) -> tuple[Figure, np.ndarray]:
    cols = min(3, n)
    rows = int(np.ceil(n / cols))
    fig = Figure(figsize=(width * cols, height * rows), layout="constrained")
    axes = np.array([fig.add_subplot(rows, cols, k + 1) for k in range(n)])
    return fig, axes


def _blank(ax, text: str) -> None:
    ax.set_axis_off()
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=9, color="0.4")


def error_vs_joints_figure(q: np.ndarray, residual: np.ndarray, bins: int = 12,
                           title: str = "Position error against each joint angle") -> Figure:
    """Per joint: |residual| of every pose (dots) and its bin means +- std (line) against the angle."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    d = np.linalg.norm(residual, axis=1) * MM
    table = binned_by_joint(q, residual, bins)
    fig, axes = _grid(q.shape[1])
    for i, ax in enumerate(axes):
        ax.scatter(np.rad2deg(q[:, i]), d, s=4, color="0.7", lw=0)
        t = table[table["joint"] == i + 1]
        ax.errorbar(t["center_deg"], t["mean_mm"], yerr=t["std_mm"], color="C0", marker="o", ms=3, capsize=2)
        ax.set_xlabel(f"q{i + 1} (deg, controller)")
        ax.set_ylabel("|error| (mm)")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    return fig


def joint_angle_errors_figure(fit: SourceFit, bins: int = 24) -> Figure:
    """Per joint: its angle error (partial residual of gear + offset terms, bin means) and the fitted harmonics."""
    theta = fit.robot.model_angles(fit.q)
    delta, weight = fit.joint_angle_errors(include=("gear", "offset"))
    table = binned_joint_errors(theta, delta, weight, bins)
    fig, axes = _grid(fit.robot.n_joints)
    for i, ax in enumerate(axes):
        t = table[table["joint"] == i + 1] if not table.empty else table
        if t.empty:
            _blank(ax, f"joint {i + 1}: not observable\n(the tool point lies on its axis)")
            continue
        ax.errorbar(t["center_angle_deg"], t["mean_arcsec"], yerr=t["sem_arcsec"], fmt="o", ms=3, capsize=2,
                    color="C0", label="data (bin mean)")
        grid = np.linspace(theta[:, i].min(), theta[:, i].max(), 300)
        offset = sum(fit.coef[j] for j, c in enumerate(fit.columns)
                     if c.joint == i + 1 and c.part == "theta_offset")
        ax.plot(np.rad2deg(grid), (fit.gear_curve(i + 1, grid) + offset) / ARCSEC, color="C3", label="fit")
        ax.set_xlabel(f"theta{i + 1} (deg, model)")
        ax.set_ylabel("angle error (arcsec)")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=8)
    fig.suptitle("Joint angle error against the joint angle (gear harmonics)")
    return fig


def torque_errors_figure(fit: SourceFit, bins: int = 16) -> Figure | None:
    """Per joint: its angle error (partial residual of the compliance term) against the gravity torque."""
    if fit.torques is None:
        return None
    delta, weight = fit.joint_angle_errors(include=("compliance",))
    table = binned_joint_errors(fit.torques, delta, weight, bins, x_name="torque_Nm", x_scale=1.0)
    comp = fit.compliance().set_index("joint")
    fig, axes = _grid(fit.robot.n_joints)
    for i, ax in enumerate(axes):
        t = table[table["joint"] == i + 1] if not table.empty else table
        if t.empty:
            _blank(ax, f"joint {i + 1}: no gravity torque,\nor not observable")
            continue
        ax.errorbar(t["center_torque_Nm"], t["mean_arcsec"], yerr=t["sem_arcsec"], fmt="o", ms=3, capsize=2)
        tau = np.linspace(fit.torques[:, i].min(), fit.torques[:, i].max(), 50)
        c = comp.loc[i + 1, "compliance_rad_per_Nm"] if comp.loc[i + 1, "selected"] else 0.0
        ax.plot(tau, c * tau / ARCSEC, color="C3", label=f"{np.rad2deg(c) * 1e3:.3g} deg/kNm")
        ax.set_xlabel(f"gravity torque joint {i + 1} (N m)")
        ax.set_ylabel("angle error (arcsec)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle("Joint angle error against the gravity torque (compliance)")
    return fig


def contributions_figure(table: pd.DataFrame, label: str = "source", top: int = 12,
                         title: str = "Share of the mean-square position error") -> Figure:
    """Horizontal bars of each source's (or group's) share, ranked, annotated with its RMS in mm."""
    t = table.sort_values("share", ascending=False).head(top).iloc[::-1]
    fig = Figure(figsize=(8, 0.4 * len(t) + 1.5), layout="constrained")
    ax = fig.add_subplot()
    colors = ["C3" if s >= 0 else "C0" for s in t["share"]]
    ax.barh(t[label].astype(str), 100 * t["share"], color=colors)
    for y, (s, r) in enumerate(zip(t["share"], t["rms_mm"])):
        ax.text(100 * s, y, f" {100 * s:.1f} % ({r:.3f} mm RMS)", va="center", fontsize=8)
    ax.set_xlabel("share of the mean-square error (%)")
    ax.set_xlim(min(0, 100 * t["share"].min() * 1.2), max(100 * t["share"].max() * 1.35, 1))
    ax.set_title(title)
    ax.grid(axis="x", alpha=0.3)
    return fig


def workspace_map_figure(positions: np.ndarray, error: np.ndarray,
                         title: str = "Position error over the workspace") -> Figure:
    """Tool positions seen from above (x-y) and from the side (x-z), coloured by |error| in mm."""
    p = np.asarray(positions, dtype=float) * MM
    e = np.asarray(error, dtype=float)
    d = (np.linalg.norm(e, axis=1) if e.ndim == 2 else np.abs(e)) * MM
    fig = Figure(figsize=(11, 4.5), layout="constrained")
    order = np.argsort(d)  # the largest errors drawn last, on top
    vmax = float(np.percentile(d, 99)) if d.size else 1.0
    for k, (a, b) in enumerate(((0, 1), (0, 2))):
        ax = fig.add_subplot(1, 2, k + 1)
        sc = ax.scatter(p[order, a], p[order, b], c=d[order], s=10, cmap="viridis", vmin=0, vmax=vmax, lw=0)
        ax.set_xlabel(f"{'xyz'[a]} (mm)")
        ax.set_ylabel(f"{'xyz'[b]} (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    fig.colorbar(sc, ax=fig.axes, label="|error| (mm)")
    fig.suptitle(title)
    return fig
