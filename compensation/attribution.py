"""Error attribution of a model against measurements: which joint, mechanism and joint
angles cause its position error. The pipeline behind ``compensate attribute`` and the
demo: residuals of the model, the residual fit per source (``analysis.residuals``), the
split of a calibrated model's difference from its nominal robot (``analysis.attribution``),
hot spots, ISO 9283 revisits, tables, figures and the summary text."""
from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from analysis import plots
from analysis.attribution import attribute as attribute_models
from analysis.hotspots import grid_hotspots, influential_joints, kmeans_hotspots
from analysis.iso9283 import pose_table
from analysis.residuals import binned_by_joint, binned_joint_errors, fit_error_sources, max_orders_for
from analysis.text import summary_text
from robots.description import Robot
from robots.error_model import error_terms_of, last_move_directions, predict_poses
from robots.io import atomic_directory, atomic_write_bytes, atomic_write_csv, atomic_write_text
from robots.transforms import fit_rigid_transform

from compensation.io.measurements import Measurements

REGISTER_ABOVE_MM = 20.0  # register "auto": a raw RMS above this is a frame mismatch, not a robot error
MM = 1e3


class AttributionError(ValueError):
    """The measurements cannot be attributed with this model (one line, for the user)."""


@dataclass
class AttributionOptions:
    orders: int = 4               # highest gear harmonic order looked for
    backlash: bool = True         # look for backlash (directions from the row order)
    register: str = "auto"        # "auto", "yes" or "no": rigid fit of the model's frame first
    alpha: float = 1e-3           # significance level of the per-source tests
    bins: int = 12                # bins per joint of the error-versus-angle tables


@dataclass
class Attribution:
    """What an attribution run found: tables (file name -> DataFrame), figures (file name ->
    matplotlib Figure), the summary text and the notes in it."""

    tables: dict[str, pd.DataFrame]
    figures: dict[str, object]
    text: str
    notes: list[str] = field(default_factory=list)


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
    target = data.target_labels()
    if target is None:
        return predict_poses(robot, q, None, direction)[:, :3, 3], None
    names = list(dict.fromkeys(target.tolist()))
    if len(names) == 1 and names[0] not in terms.targets:
        return predict_poses(robot, q, None, direction)[:, :3, 3], None
    missing = [n for n in names if n not in terms.targets]
    if missing:
        raise AttributionError(f"target '{missing[0]}' of the measurements is not in the model "
                               f"(model targets: {', '.join(terms.targets) or 'none'})")
    pred = np.zeros((len(data), 3))
    tools = np.zeros((len(data), 4, 4))
    for name in names:
        rows = target == name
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
    if data.named_targets:
        base = np.char.add(np.char.add(base, "/"), data.target_labels())
    return base


def _residuals(robot: Robot, data: Measurements, directions, register: str, notes: list[str]):
    """(robot, predicted, tools, residual), the robot registered to the measurements first
    when ``register`` says so (or, for "auto", when the raw RMS says the frames differ)."""
    predicted, tools = measured_points(robot, data, directions)
    residual = data.p - predicted
    raw_rms = float(np.sqrt(np.mean(np.sum(residual ** 2, axis=1))) * MM)
    if register == "yes" or (register == "auto" and raw_rms > REGISTER_ABOVE_MM):
        T, _ = fit_rigid_transform(predicted, data.p)
        robot = robot.replace(base=T @ robot.base)
        predicted, tools = measured_points(robot, data, directions)
        residual = data.p - predicted
        notes.append(f"The model's frame was registered to the measurements by a rigid fit first "
                     f"(raw RMS {raw_rms:.3f} mm; moved by {np.linalg.norm(T[:3, 3]) * MM:.1f} mm, "
                     f"{np.rad2deg(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))):.3f} deg).")
    return robot, predicted, tools, residual


def _fit_sources(robot: Robot, data: Measurements, residual, directions, tools, options: AttributionOptions,
                 notes: list[str]):
    """The residual fit per source, with as many parameters as the poses carry."""
    N = len(data)
    compliance = bool(robot.has_masses or robot.payload_mass > 0)
    geometry = "full" if 3 * N >= 2 * (5 * robot.n_joints + 12) else "offsets"
    if geometry != "full":
        notes.append(f"Only {N} poses: of the geometry, only the joint zero offsets are fitted.")
    use_orders = max_orders_for(N, robot.n_joints, geometry, compliance, options.backlash, options.orders)
    if not use_orders:
        notes.append(f"Gear harmonics not looked for: {N} poses are too few.")
    elif len(use_orders) < options.orders:
        notes.append(f"Gear harmonics looked for up to {len(use_orders)} per revolution only: {N} poses.")
    try:
        return fit_error_sources(robot, data.q, residual, orders=use_orders, geometry=geometry,
                                 compliance=compliance, directions=directions, tools=tools, alpha=options.alpha)
    except ValueError as exc:
        raise AttributionError(str(exc)) from None


def _residual_frame(robot: Robot, data: Measurements, predicted, residual, remainder) -> pd.DataFrame:
    res_df = pd.DataFrame({f"q{i + 1}_deg": np.rad2deg(data.q[:, i]) for i in range(robot.n_joints)})
    if data.id is not None:
        res_df.insert(0, "id", data.id)
    if data.named_targets:
        res_df["target"] = data.target_labels()
    for k, a in enumerate("xyz"):
        res_df[f"measured_{a}_mm"] = data.p[:, k] * MM
    for k, a in enumerate("xyz"):
        res_df[f"predicted_{a}_mm"] = predicted[:, k] * MM
    for k, a in enumerate("xyz"):
        res_df[f"d{a}_mm"] = residual[:, k] * MM
    res_df["error_mm"] = np.linalg.norm(residual, axis=1) * MM
    res_df["unexplained_mm"] = np.linalg.norm(remainder, axis=1) * MM
    return res_df


def attribute_errors(robot: Robot, data: Measurements, nominal: Robot | None = None,
                     options: AttributionOptions | None = None, model_name: str | None = None,
                     notes: list[str] | None = None) -> Attribution:
    """Residuals of ``robot`` on the measurements, fitted per source (what is left of the
    geometry, joint compliance, gear harmonics, backlash), ranked by their share of the
    mean-square error, with the joint-space hot spots; with ``nominal``, the model's
    difference from it split over the parameter groups."""
    o = options or AttributionOptions()
    notes = list(notes or [])
    directions = None
    if o.backlash:  # the file's dir1..dirN columns, else the row order
        directions = data.direction if data.direction is not None else last_move_directions(data.q)
    if np.any(error_terms_of(robot).backlash) and directions is None:
        notes.append("The model's backlash is not applied (--no-backlash: no directions).")
    robot, predicted, tools, residual = _residuals(robot, data, directions, o.register, notes)
    fit = _fit_sources(robot, data, residual, directions, tools, o, notes)
    attribution = attribute_models(robot, nominal, data.q, directions=directions) if nominal is not None else None

    hot = grid_hotspots(data.q, residual)
    ids = revisit_ids(data)
    iso = pose_table(ids, predicted * MM, data.p * MM) if len(set(ids)) < len(data) else pd.DataFrame()
    theta = robot.model_angles(data.q)
    delta, weight = fit.joint_angle_errors(include=("gear", "offset"))
    tables = {
        "residuals.csv": _residual_frame(robot, data, predicted, residual, fit.remainder),
        "sources.csv": fit.sources(),
        "groups.csv": fit.groups(),
        "harmonics.csv": fit.harmonics(),
        "binned_by_joint.csv": binned_by_joint(data.q, residual, o.bins),
        "joint_angle_errors.csv": binned_joint_errors(theta, delta, weight, 2 * o.bins),
        "influential_joints.csv": influential_joints(data.q, residual),
        "hotspots.csv": hot,
        "hotspots_kmeans.csv": kmeans_hotspots(data.q, residual),
    }
    if fit.torques is not None:
        tables["compliance.csv"] = fit.compliance()
        d_c, w_c = fit.joint_angle_errors(include=("compliance",))
        tables["torque_errors.csv"] = binned_joint_errors(fit.torques, d_c, w_c, o.bins, "torque_Nm", 1.0)
    if directions is not None:
        tables["backlash.csv"] = fit.backlash()
    if attribution is not None:
        tables["attribution.csv"] = attribution.groups
        tables["attribution_parameters.csv"] = attribution.parameters.drop(columns=["deviation"])
    if not iso.empty:
        tables["iso9283_poses.csv"] = iso

    figures = {
        "error_vs_joints.png": plots.error_vs_joints_figure(data.q, residual, o.bins),
        "joint_angle_errors.png": plots.joint_angle_errors_figure(fit),
        "contributions.png": plots.contributions_figure(fit.sources()),
        "workspace_map.png": plots.workspace_map_figure(data.p, residual),
    }
    torque_fig = plots.torque_errors_figure(fit)
    if torque_fig is not None:
        figures["torque_errors.png"] = torque_fig
    if attribution is not None:
        figures["attribution.png"] = plots.contributions_figure(
            attribution.groups, label="group", title=f"{robot.name} against {nominal.name}: share per group")
    text = summary_text(fit, attribution, model_name=model_name or robot.name,
                        reference_name=nominal.name if nominal is not None else "the nominal robot",
                        notes=notes, hotspots=hot, iso=iso)
    return Attribution(tables, figures, text, notes)


def write_attribution(result: Attribution, out_dir: str | Path) -> list[str]:
    """The tables (CSV), figures (PNG) and summary.txt of an attribution in out_dir, published
    together (robots.io.atomic_directory: an interrupted run leaves the previous set)."""
    with atomic_directory(Path(out_dir), command="compensate attribute") as stage:
        for name, df in result.tables.items():
            atomic_write_csv(df, stage / name)
        for name, fig in result.figures.items():
            atomic_write_figure(fig, stage / name)
        atomic_write_text(stage / "summary.txt", result.text)
    return [*result.tables, *result.figures, "summary.txt"]
