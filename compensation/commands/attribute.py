"""`compensate attribute`: which joint, mechanism and joint angles cause a model's position error."""
from __future__ import annotations

import io
from pathlib import Path

import click
import numpy as np
import pandas as pd

from analysis import plots
from analysis.attribution import attribute as attribute_models
from analysis.hotspots import grid_hotspots, influential_joints, kmeans_hotspots
from analysis.iso9283 import pose_table
from analysis.residuals import binned_by_joint, binned_joint_errors, fit_error_sources, max_orders_for
from analysis.text import summary_text
from robots.description import DescriptionError, Robot, load_robot
from robots.error_model import error_terms_of, last_move_directions, predict_poses
from robots.io import atomic_directory, atomic_write_bytes, atomic_write_csv, atomic_write_text, check_writable
from robots.transforms import fit_rigid_transform

from ..cli import UserInputError
from ..sensors.tracker import Measurements, read_measurements

REGISTER_ABOVE_MM = 20.0  # --register auto: a raw RMS above this is a frame mismatch, not a robot error
MM = 1e3


def atomic_write_figure(fig, path: Path, dpi: int = 110) -> None:
    """Save a matplotlib Figure as PNG, atomically: rendered to memory, then robots.io.atomic_write_bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    atomic_write_bytes(Path(path), buf.getvalue())


def nominal_of(robot: Robot) -> str | None:
    """The nominal robot a calibrated model (or a truth file) names under its `calibration:` extras."""
    spec = robot.extras.get("calibration")
    if not isinstance(spec, dict):
        return None
    for key in ("nominal", "nominal_robot", "robot"):
        if isinstance(spec.get(key), str):
            return spec[key]
    truth = spec.get("truth")
    if isinstance(truth, dict):
        for key in ("nominal_path", "nominal"):
            value = truth.get(key)
            if isinstance(value, str) and (Path(value).exists() or not value.startswith("<")):
                return value
    return None


def measured_points(robot: Robot, data: Measurements, direction: np.ndarray | None = None,
                    ) -> tuple[np.ndarray, np.ndarray | None]:
    """Predicted positions (N, 3) of every row's measured point, and per-row flange -> point frames.

    direction: (N, n) the sign each joint last moved, for the model's backlash (None: not applied).
    """
    terms = error_terms_of(robot)
    q = data.q
    if data.target is None:
        return predict_poses(robot, q, None, direction)[:, :3, 3], None
    names = list(dict.fromkeys(data.target.tolist()))
    if len(names) == 1 and names[0] not in terms.targets:
        return predict_poses(robot, q, None, direction)[:, :3, 3], None
    missing = [n for n in names if n not in terms.targets]
    if missing:
        raise UserInputError(f"target '{missing[0]}' of the measurements is not in the model "
                             f"(model targets: {', '.join(terms.targets) or 'none'})")
    pred = np.zeros((len(data), 3))
    tools = np.zeros((len(data), 4, 4))
    for name in names:
        rows = data.target == name
        pred[rows] = predict_poses(robot, q[rows], name, None if direction is None else direction[rows])[:, :3, 3]
        T = np.eye(4)
        T[:3, 3] = terms.targets[name]
        tools[rows] = T
    return pred, tools


def revisit_ids(data: Measurements) -> np.ndarray:
    """A pose id per row for ISO 9283: the file's id column, else equal joint angles (and target)."""
    if data.id is not None:
        base = np.asarray(data.id).astype(str)
    else:
        key = np.round(np.rad2deg(data.q), 6)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        base = inv.ravel().astype(str)
    if data.target is not None:
        base = np.char.add(np.char.add(base, "/"), data.target.astype(str))
    return base


@click.command(name="attribute")
@click.option("--model", "model_path", required=True, metavar="MODEL",
              help="Bundled robot name or a description / calibrated model YAML.")
@click.option("--measurements", "measurements_path", required=True, type=click.Path(dir_okay=False),
              metavar="M.csv", help="Measurements: q1_deg ... qN_deg and x_mm, y_mm, z_mm (optional target, id, t_s).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="Output directory for the tables (CSV), plots (PNG) and summary.txt.")
@click.option("--nominal", "nominal_path", default=None, metavar="R",
              help="Reference robot for the attribution of a calibrated model (default: the one the model's "
                   "calibration: extras name, if any).")
@click.option("--orders", type=click.IntRange(1, 4), default=4, show_default=True,
              help="Highest gear harmonic order to look for (fewer when there are few poses).")
@click.option("--backlash/--no-backlash", default=True, show_default=True,
              help="Look for backlash (and apply the model's own), with each axis' last-move direction "
                   "taken from the row order (rows in visiting order; + before the first row).")
@click.option("--register", type=click.Choice(["auto", "yes", "no"]), default="auto", show_default=True,
              help=f"Fit a rigid transform of the model's frame to the measurements first "
                   f"(auto: when the raw RMS error is above {REGISTER_ABOVE_MM:g} mm).")
@click.option("--alpha", type=click.FloatRange(1e-12, 0.5), default=1e-3, show_default=True,
              help="Significance level of the per-source tests.")
@click.option("--bins", type=click.IntRange(2, 100), default=12, show_default=True,
              help="Bins per joint of the error-versus-angle tables.")
def command(model_path, measurements_path, out_dir, nominal_path, orders, backlash, register, alpha, bins):
    """Find which joints, mechanisms and joint angles cause a model's position error.

    Computes residuals (measured - predicted positions) of the model, fits what is left
    of the geometry together with joint compliance, gear harmonics (1 to --orders times
    per revolution) and backlash, ranks the sources by their share of the mean-square
    error, finds the joint-space regions with the largest errors, and, for a calibrated
    model, splits its difference from the nominal robot over the parameter groups.
    Writes CSV tables, PNG plots and summary.txt to DIR, and prints the summary.

    \b
    Example:
      compensate attribute --model calib/model.yaml --measurements check.csv --out calib/attribution
      compensate attribute --model kuka_kr210_r2700 --measurements run/measurements.csv --out attr
    """
    robot = load_robot(model_path)
    data = read_measurements(measurements_path, robot.n_joints)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UserInputError(f"--out {out}: exists and is not a directory")
    check_writable(out, directory=True, command="compensate attribute")
    N = len(data)
    notes = []

    directions = None
    if backlash:  # the file's dir1..dirN columns, else the row order
        directions = data.direction if data.direction is not None else last_move_directions(data.q)
    if np.any(error_terms_of(robot).backlash) and directions is None:
        notes.append("The model's backlash is not applied (--no-backlash: no directions).")
    predicted, tools = measured_points(robot, data, directions)
    residual = data.positions - predicted
    raw_rms = float(np.sqrt(np.mean(np.sum(residual ** 2, axis=1))) * MM)
    if register == "yes" or (register == "auto" and raw_rms > REGISTER_ABOVE_MM):
        T, _ = fit_rigid_transform(predicted, data.positions)
        robot = robot.replace(base=T @ robot.base)
        predicted, tools = measured_points(robot, data, directions)
        residual = data.positions - predicted
        notes.append(f"The model's frame was registered to the measurements by a rigid fit first "
                     f"(raw RMS {raw_rms:.3f} mm; moved by {np.linalg.norm(T[:3, 3]) * MM:.1f} mm, "
                     f"{np.rad2deg(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))):.3f} deg).")

    compliance = bool(robot.has_masses or robot.payload_mass > 0)
    geometry = "full" if 3 * N >= 2 * (5 * robot.n_joints + 12) else "offsets"
    if geometry != "full":
        notes.append(f"Only {N} poses: of the geometry, only the joint zero offsets are fitted.")
    use_orders = max_orders_for(N, robot.n_joints, geometry, compliance, backlash, orders)
    if not use_orders:
        notes.append(f"Gear harmonics not looked for: {N} poses are too few.")
    elif len(use_orders) < orders:
        notes.append(f"Gear harmonics looked for up to {len(use_orders)} per revolution only: {N} poses.")
    try:
        fit = fit_error_sources(robot, data.q, residual, orders=use_orders, geometry=geometry,
                                compliance=compliance, directions=directions, tools=tools, alpha=alpha)
    except ValueError as exc:
        raise UserInputError(f"{measurements_path}: {exc}") from None

    attribution = None
    reference_name = None
    nominal_ref = nominal_path or nominal_of(robot)
    if nominal_ref:
        try:
            nominal = load_robot(nominal_ref)
        except DescriptionError as exc:
            if nominal_path:
                raise
            notes.append(f"No attribution against the nominal robot: {exc}")
            nominal = None
        if nominal is not None:
            attribution = attribute_models(robot, nominal, data.q, directions=directions)
            reference_name = nominal.name

    hot = grid_hotspots(data.q, residual)
    hot_k = kmeans_hotspots(data.q, residual)
    ids = revisit_ids(data)
    iso = pose_table(ids, predicted * MM, data.positions * MM) if len(set(ids)) < N else pd.DataFrame()

    # ---- tables
    res_df = pd.DataFrame({f"q{i + 1}_deg": np.rad2deg(data.q[:, i]) for i in range(robot.n_joints)})
    if data.id is not None:
        res_df.insert(0, "id", data.id)
    if data.target is not None:
        res_df["target"] = data.target
    for k, a in enumerate("xyz"):
        res_df[f"measured_{a}_mm"] = data.positions[:, k] * MM
    for k, a in enumerate("xyz"):
        res_df[f"predicted_{a}_mm"] = predicted[:, k] * MM
    for k, a in enumerate("xyz"):
        res_df[f"d{a}_mm"] = residual[:, k] * MM
    res_df["error_mm"] = np.linalg.norm(residual, axis=1) * MM
    res_df["unexplained_mm"] = np.linalg.norm(fit.remainder, axis=1) * MM

    theta = robot.model_angles(data.q)
    delta, weight = fit.joint_angle_errors(include=("gear", "offset"))
    tables = {
        "residuals.csv": res_df,
        "sources.csv": fit.sources(),
        "groups.csv": fit.groups(),
        "harmonics.csv": fit.harmonics(),
        "binned_by_joint.csv": binned_by_joint(data.q, residual, bins),
        "joint_angle_errors.csv": binned_joint_errors(theta, delta, weight, 2 * bins),
        "influential_joints.csv": influential_joints(data.q, residual),
        "hotspots.csv": hot,
        "hotspots_kmeans.csv": hot_k,
    }
    if fit.torques is not None:
        tables["compliance.csv"] = fit.compliance()
        d_c, w_c = fit.joint_angle_errors(include=("compliance",))
        tables["torque_errors.csv"] = binned_joint_errors(fit.torques, d_c, w_c, bins, "torque_Nm", 1.0)
    if directions is not None:
        tables["backlash.csv"] = fit.backlash()
    if attribution is not None:
        tables["attribution.csv"] = attribution.groups
        tables["attribution_parameters.csv"] = attribution.parameters.drop(columns=["deviation"])
    if not iso.empty:
        tables["iso9283_poses.csv"] = iso

    # ---- figures
    figures = {
        "error_vs_joints.png": plots.error_vs_joints_figure(data.q, residual, bins),
        "joint_angle_errors.png": plots.joint_angle_errors_figure(fit),
        "contributions.png": plots.contributions_figure(fit.sources()),
        "workspace_map.png": plots.workspace_map_figure(data.positions, residual),
    }
    torque_fig = plots.torque_errors_figure(fit)
    if torque_fig is not None:
        figures["torque_errors.png"] = torque_fig
    if attribution is not None:
        figures["attribution.png"] = plots.contributions_figure(
            attribution.groups, label="group", title=f"{robot.name} against {reference_name}: share per group")

    text = summary_text(fit, attribution, model_name=f"{Path(str(model_path)).name}",
                        reference_name=reference_name or "the nominal robot", notes=notes, hotspots=hot, iso=iso)
    with atomic_directory(out, command="compensate attribute") as stage:  # the whole set, or the old one
        for name, df in tables.items():
            atomic_write_csv(df, stage / name)
        for name, fig in figures.items():
            atomic_write_figure(fig, stage / name)
        atomic_write_text(stage / "summary.txt", text)
    click.echo(text, nl=False)
    click.echo(f"wrote {len(tables)} tables, {len(figures)} plots and summary.txt to {out}")

