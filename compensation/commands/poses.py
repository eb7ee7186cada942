"""`compensate poses`: calibration poses for a laser tracker (or, with --camera, board views for
the tool camera), informative and quick to visit."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np
import pandas as pd

from robots.description import load_robot
from robots.io import atomic_write_csv, check_writable

from compensation.commands._parsing import split_list, vector_mm


@click.command(name="poses")
@click.option("--robot", "robot_name", required=True, metavar="R", help="Bundled robot name or description YAML.")
@click.option("--n", "n_poses", default=60, show_default=True, type=click.IntRange(min=1), help="Number of poses.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False), metavar="poses.csv",
              help="Output joints table: id, q1_deg ... qN_deg, in visiting order.")
@click.option("--terms", default="geometry,compliance,gear", show_default=True, metavar="LAYERS",
              help="The model the poses must identify (geometry, compliance, gear).")
@click.option("--tracker-mm", default=None, metavar="X,Y,Z",
              help="Tracker head position in the robot's world frame, mm. Default: the world origin if the "
                   "description places the robot (base not identity), else 1.2 reaches in front of the robot, "
                   "0.3 reach up.")
@click.option("--reflector-mm", default=None, metavar="X,Y,Z",
              help="Measured point in the flange frame, mm (default: the robot's tool point). It must sit off "
                   "the flange axis.")
@click.option("--acceptance-deg", default=30.0, show_default=True, type=click.FloatRange(1.0, 90.0),
              help="Reflector acceptance half-angle about the tool z axis (1.5\" red-ring reflector: 30).")
@click.option("--candidates", default=None, type=click.IntRange(min=100),
              help="Random configurations drawn per round (default 20000; with --camera, 3000 board views).")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--no-collision", is_flag=True, help="Skip the Drake collision check against the cell.")
@click.option("--dwell-s", default=1.0, show_default=True, type=click.FloatRange(min=0.0),
              help="Tracker measuring time at each pose.")
@click.option("--settle-s", default=0.5, show_default=True, type=click.FloatRange(min=0.0))
@click.option("--speed", default=1.0, show_default=True, type=click.FloatRange(0.01, 1.0),
              help="Fraction of the joints' velocity and acceleration limits for the time estimate.")
@click.option("--camera", "camera_plan", is_flag=True,
              help="Plan board views for a camera + IMU calibration (compensate fuse) instead of tracker poses.")
@click.option("--log", "log_dir", default=None, type=click.Path(exists=True, file_okay=False), metavar="DIR",
              help="--camera: a EuRoC log whose cam0/sensor.yaml gives the camera, the boards and the mount.")
@click.option("--camera-yaml", default=None, type=click.Path(exists=True, dir_okay=False), metavar="FILE",
              help="--camera: the camera's sensor.yaml (EuRoC: intrinsics, resolution, distortion; boards optional).")
@click.option("--boards", "boards_file", default=None, type=click.Path(exists=True, dir_okay=False), metavar="FILE",
              help="--camera: YAML with a 'boards' list (poses in the robot description's world frame); default: "
                   "the boards of the sensor.yaml.")
@click.option("--boards-frame", type=click.Choice(["world", "base"]), default="world", show_default=True,
              help="--camera: the frame of the boards' poses: the robot description's world (its base places the "
                   "robot there) or the robot's base frame.")
@click.option("--hand-eye-mm", default=None, metavar="X,Y,Z",
              help="--camera: flange -> camera translation, mm (default: the model's hand_eye, else the sensor.yaml's "
                   "T_flange_cam mount).")
@click.option("--hand-eye-rpy-deg", default=None, metavar="R,P,Y", help="--camera: flange -> camera roll, pitch, yaw.")
@click.option("--max-minutes", default=None, type=click.FloatRange(min=0.1),
              help="--camera: drop the least informative views until the run fits in this robot time.")
def command(robot_name, n_poses, out_path, terms, tracker_mm, reflector_mm, acceptance_deg, candidates, seed,
            no_collision, dwell_s, settle_s, speed, camera_plan, log_dir, camera_yaml, boards_file, hand_eye_mm,
            hand_eye_rpy_deg, max_minutes, boards_frame):
    """Plan calibration poses: inside the joint limits, collision-free in the cell, the
    reflector in the tracker's line of sight, chosen to maximise the information for the
    model (greedy D-optimal on the identification Jacobian) and ordered for short travel
    (nearest neighbour + 2-opt on the move time). Prints the estimated robot time.

    Line of sight, a simple model: the measured point above the table top, within the
    tracker's range (1-20 m), the reflector facing the tracker within its acceptance angle,
    and the beam clear of the arm's links. The measured point must sit off the flange axis
    (50 mm or more is good), or two wrist parameters become nearly unobservable.

    With --camera: board views for the tool camera (compensation.fusion.board_poses): the
    whole-tag count in the image, the viewing distance and tilt, the joint limits and the
    cell's collisions decide what is feasible; the same D-optimal choice (on the camera's
    6-DoF pose Jacobian, hand-eye included) and travel order follow. The camera and the
    boards come from a log's cam0/sensor.yaml (--log) or a sensor.yaml (--camera-yaml) and
    --boards; the boards' poses are in the robot description's world frame (its base places
    the robot there). The hand-eye: --hand-eye-mm/--hand-eye-rpy-deg, else the model's
    hand_eye key (a fused model.yaml), else the mount the sensor.yaml records.

    \b
    Example:
      compensate poses --robot kuka_kr210_r2700 --n 60 --out poses.csv
      compensate poses --robot kuka_kr210_r2700 --n 120 --reflector-mm 60,40,100 --tracker-mm 3000,0,800 --out poses.csv
      compensate poses --camera --robot run/nominal.yaml --log run --n 120 --out views.csv
    """
    check_writable(out_path)
    robot = load_robot(robot_name)
    say = lambda text: click.echo(f"poses: {text}")  # noqa: E731
    if camera_plan:
        for given, name in ((tracker_mm, "--tracker-mm"), (reflector_mm, "--reflector-mm")):
            if given is not None:
                raise click.UsageError(f"{name} is for tracker poses; --camera plans board views")
        _board_views(robot, n_poses, out_path, terms, candidates or 3000, seed, no_collision, dwell_s, settle_s, speed,
                     log_dir, camera_yaml, boards_file, hand_eye_mm, hand_eye_rpy_deg, max_minutes, boards_frame, say)
        return
    if any(v is not None for v in (log_dir, camera_yaml, boards_file, hand_eye_mm, hand_eye_rpy_deg, max_minutes)):
        raise click.UsageError("--log, --camera-yaml, --boards, --hand-eye-* and --max-minutes need --camera")
    from compensation.calibration.pose_planning import PosePlanOptions, plan_poses  # noqa: PLC0415

    options = PosePlanOptions(n=n_poses, seed=seed, candidates=candidates or 20000,
                              layers=split_list(terms) or ("geometry",),
                              tracker_position=vector_mm(tracker_mm, "--tracker-mm"),
                              reflector=vector_mm(reflector_mm, "--reflector-mm"), acceptance_deg=acceptance_deg,
                              collision=not no_collision, dwell_s=dwell_s, settle_s=settle_s, speed=speed,
                              progress=say)
    plan = plan_poses(robot, options)
    for w in plan.warnings:
        say(f"warning: {w}")
    df = pd.DataFrame({"id": np.arange(len(plan.q))})
    for i in range(plan.q.shape[1]):
        df[f"q{i + 1}_deg"] = np.rad2deg(plan.q[:, i])
    atomic_write_csv(df, Path(out_path), float_format="%.6f")
    say(f"tracker at {', '.join(f'{v * 1e3:.0f}' for v in plan.tracker_position)} mm; observability O1 "
        f"{plan.observability:.3f} for {plan.n_parameters} parameters (random feasible poses: "
        f"{plan.random_observability:.3f})")
    click.echo(f"estimated robot time: {plan.duration_s / 60:.1f} min for {len(plan.q)} poses "
               f"({plan.duration_method})")
    click.echo(f"wrote {len(plan.q)} poses to {out_path}")


def _camera_inputs(robot, log_dir, camera_yaml, boards_file, hand_eye_mm, hand_eye_rpy_deg, boards_frame="world"):
    """(T_flange_cam, camera, boards in the robot's base frame, where each came from) from the files and options."""
    import yaml  # noqa: PLC0415

    from robots.description import hand_eye_of  # noqa: PLC0415
    from robots.transforms import invert_transform, xyz_rpy_to_transform  # noqa: PLC0415

    from compensation.io.euroc import read_camera_yaml  # noqa: PLC0415
    from compensation.vision.boards import boards_from_dict  # noqa: PLC0415

    if (log_dir is None) == (camera_yaml is None):
        raise click.UsageError("--camera needs the camera: give --log DIR or --camera-yaml FILE (one of them)")
    if camera_yaml is None:
        found = [p for p in (Path(log_dir) / "cam0" / "sensor.yaml", Path(log_dir) / "mav0" / "cam0" / "sensor.yaml")
                 if p.is_file()]
        if not found:
            raise FileNotFoundError(f"{log_dir}: no cam0/sensor.yaml (a EuRoC log directory)")
        camera_yaml = found[0]
    camera, _, extras = read_camera_yaml(Path(camera_yaml))
    if boards_file is not None:
        data = yaml.safe_load(Path(boards_file).read_text())
        items = data.get("boards") if isinstance(data, dict) else data
        if not isinstance(items, list) or not items:
            raise ValueError(f"{boards_file}: boards: expected a list of boards (compensation.vision.boards dicts)")
        boards_source = str(boards_file)
    else:
        items = extras.get("boards")
        if not isinstance(items, list) or not items:
            raise ValueError(f"{camera_yaml}: boards: the sensor.yaml lists no boards; give --boards FILE")
        boards_source = f"{camera_yaml} (frame: {extras.get('boards_frame', 'world')})"
    try:
        boards = boards_from_dict(items)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{boards_file or camera_yaml}: {exc}") from None
    to_base = invert_transform(robot.base) if boards_frame == "world" else np.eye(4)
    for b in boards:  # the robot description's world frame -> its base frame
        b.T_world_board = to_base @ b.T_world_board
    far = min(float(np.linalg.norm(b.T_world_board[:3, 3])) for b in boards)
    if far > 1.5 * robot.reach():
        raise ValueError(f"{boards_file or camera_yaml}: boards: the nearest board is {far:.2f} m from {robot.name}'s "
                         f"base (reach {robot.reach():.2f} m): are the boards' poses in the frame --boards-frame "
                         f"{boards_frame} says (world: the one {robot.path}'s base is given in)?")
    if hand_eye_mm is not None or hand_eye_rpy_deg is not None:
        xyz = vector_mm(hand_eye_mm or "0,0,0", "--hand-eye-mm")
        rpy = vector_mm(hand_eye_rpy_deg or "0,0,0", "--hand-eye-rpy-deg") * 1e3
        X, he_source = xyz_rpy_to_transform(xyz, np.deg2rad(rpy)), "--hand-eye-mm/--hand-eye-rpy-deg"
    elif (X := hand_eye_of(robot)) is not None:
        he_source = f"{robot.path} (hand_eye)"
    elif isinstance(extras.get("T_flange_cam"), dict):
        m = extras["T_flange_cam"]
        try:
            X = np.asarray(m["data"], dtype=float).reshape(int(m.get("rows", 4)), int(m.get("cols", 4)))
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{camera_yaml}: T_flange_cam: expected {{data: [16 numbers], rows: 4, cols: 4}}") from None
        if X.shape != (4, 4):
            raise ValueError(f"{camera_yaml}: T_flange_cam: expected a 4 x 4 matrix")
        he_source = f"{camera_yaml} (T_flange_cam, the mount the log records)"
    else:
        raise ValueError(f"{robot.path}: hand_eye: no flange -> camera transform in the model or the sensor.yaml; "
                         "give --hand-eye-mm and --hand-eye-rpy-deg")
    return X, camera, boards, {"boards": boards_source, "hand_eye": he_source, "camera": str(camera_yaml)}


def _board_views(robot, n_poses, out_path, terms, candidates, seed, no_collision, dwell_s, settle_s, speed,
                 log_dir, camera_yaml, boards_file, hand_eye_mm, hand_eye_rpy_deg, max_minutes, boards_frame, say):
    from compensation.fusion.board_poses import BoardPoseOptions, plan_board_poses  # noqa: PLC0415

    X, camera, boards, sources = _camera_inputs(robot, log_dir, camera_yaml, boards_file, hand_eye_mm,
                                                hand_eye_rpy_deg, boards_frame)
    say(f"camera {camera.width} x {camera.height} from {sources['camera']}; {len(boards)} boards from "
        f"{sources['boards']}; hand-eye from {sources['hand_eye']}")
    options = BoardPoseOptions(n=n_poses, seed=seed, candidates=candidates,
                               layers=split_list(terms) or ("geometry",), collision=not no_collision,
                               dwell_s=dwell_s, settle_s=settle_s, speed=speed,
                               max_duration_s=None if max_minutes is None else 60.0 * max_minutes, progress=say)
    plan = plan_board_poses(robot.replace(base=np.eye(4)), X, camera, boards, options)
    df = pd.DataFrame({"id": np.arange(len(plan.q))})
    for i in range(plan.q.shape[1]):
        df[f"q{i + 1}_deg"] = np.rad2deg(plan.q[:, i])
    df["board"] = [boards[int(b)].name for b in plan.board]
    df["tags_in_view"] = plan.n_tags.astype(int)
    df["distance_mm"] = plan.distance * 1e3
    atomic_write_csv(df, Path(out_path), float_format="%.6f")
    say(f"observability O1 {plan.observability:.3f} for {plan.n_parameters} parameters (random feasible views: "
        f"{plan.random_observability:.3f}); {int(plan.n_tags.min())}-{int(plan.n_tags.max())} whole tags in view")
    click.echo(f"estimated robot time: {plan.duration_s / 60:.1f} min for {len(plan.q)} views")
    click.echo(f"wrote {len(plan.q)} board views to {out_path}")
