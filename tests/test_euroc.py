"""EuRoC-layout logs: the reader round-trips the writer and rejects each kind of bad file
with one line that names the file and the row."""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from compensation.vision.boards import TagBoard, boards_to_dict
from compensation.vision.camera import CameraModel
from compensation.io.joint_stream import JointStream
from compensation.io.euroc import GroundTruth, read_euroc, write_euroc
from compensation.vio.imu_model import ImuModel, imu_times
from compensation.cell.imu import simulate_imu
from robots.io import TableError
from robots.transforms import xyz_rpy_to_transform

EPOCH = 1_700_000_000_000_000_000
CAM = CameraModel(width=160, height=128, fx=140.0, fy=141.0, cx=79.5, cy=63.5, rate_hz=50.0)


def _log(tmp_path: Path, n_frames: int = 6, with_gt: bool = True, with_joints: bool = True):
    rng = np.random.default_rng(0)
    t = imu_times(0.0, 0.5)
    n = len(t)
    imu = simulate_imu(t, (rng.normal(0, 0.3, (n, 3)), rng.normal(0, 1, (n, 3)) + [0, 0, 9.81]), ImuModel(), rng)
    imu_stamps = EPOCH + np.round(t * 1e9).astype(np.int64)
    cam_stamps = EPOCH + 3_000_000 + np.arange(n_frames, dtype=np.int64) * 20_000_000  # +3 ms offset
    frames = [rng.integers(0, 256, (CAM.height, CAM.width), dtype=np.uint8) for _ in range(n_frames)]
    consumed = []

    def stream():
        for f in frames:
            consumed.append(1)
            yield f

    T_imu_cam = xyz_rpy_to_transform([0.01, -0.02, 0.05], np.deg2rad([90.0, 0.0, 10.0]))
    joints = JointStream(EPOCH + np.arange(10, dtype=np.int64) * 4_000_000, rng.normal(0, 1, (10, 6)),
                         rng.normal(0, 1, (10, 6))) if with_joints else None
    gt = None
    if with_gt:
        T = np.stack([xyz_rpy_to_transform(rng.normal(0, 1, 3), rng.normal(0, 1, 3)) for _ in range(n)])
        gt = GroundTruth(imu_stamps, T, rng.normal(0, 0.1, (n, 3)))
    boards = [TagBoard(T_world_board=xyz_rpy_to_transform([1, 0, 0], [0, 0, 0.5]))]
    out = write_euroc(tmp_path / "log", CAM, cam_stamps, stream(), imu, ImuModel(), imu_stamps, T_imu_cam, joints, gt,
                      extras={"boards": boards_to_dict(boards), "truth": {"camera_offset_s": 0.003}})
    return out, dict(imu=imu, imu_stamps=imu_stamps, cam_stamps=cam_stamps, frames=frames, T_imu_cam=T_imu_cam,
                     joints=joints, gt=gt, consumed=consumed, boards=boards)


def test_round_trip(tmp_path):
    out, w = _log(tmp_path)
    log = read_euroc(out)
    assert log.camera == CAM
    assert np.allclose(log.T_imu_cam, w["T_imu_cam"], atol=1e-15)
    assert np.array_equal(log.cam_stamps_ns, w["cam_stamps"])
    assert all(np.array_equal(a, b) for a, b in zip(log.images(), w["frames"]))   # lossless PNG
    assert np.array_equal(log.imu_stamps_ns, w["imu_stamps"])
    assert np.allclose(log.imu.gyro, w["imu"].gyro, rtol=1e-11, atol=1e-14)
    assert np.allclose(log.imu.accel, w["imu"].accel, rtol=1e-11, atol=1e-14)
    assert log.t0_ns == EPOCH and np.isclose(log.cam_times_s[0], 0.003)
    assert log.imu_model == ImuModel()
    assert np.allclose(log.joints.q, w["joints"].q) and np.allclose(log.joints.q_cmd, w["joints"].q_cmd)
    gt = log.groundtruth
    assert np.allclose(gt.T_world_imu, w["gt"].T_world_imu, atol=1e-10)
    assert np.allclose(gt.v_world, w["gt"].v_world)
    assert np.allclose(gt.gyro_bias, w["imu"].gyro_bias, atol=1e-12)      # true biases, from the IMU
    assert np.allclose(log.boards[0].T_world_board, w["boards"][0].T_world_board, atol=1e-12)
    assert log.cam_extras["truth"]["camera_offset_s"] == 0.003
    assert len(w["consumed"]) == 6
    # EuRoC headers, as other tools (evo, Kalibr, OpenVINS) read them
    assert (out / "cam0" / "data.csv").read_text().splitlines()[0] == "#timestamp [ns],filename"
    assert (out / "imu0" / "data.csv").read_text().startswith("#timestamp [ns],w_RS_S_x [rad s^-1],")
    assert (out / "state_groundtruth_estimate0" / "data.csv").read_text().startswith("#timestamp,p_RS_R_x [m],")
    assert log.root == out


def test_reader_accepts_a_parent_mav0_directory_and_optional_streams(tmp_path):
    out, _ = _log(tmp_path, with_gt=False, with_joints=False)
    parent = tmp_path / "MH_01"
    parent.mkdir()
    out.rename(parent / "mav0")
    log = read_euroc(parent)
    assert log.groundtruth is None and log.joints is None and len(log.image_paths) == 6


def test_writer_refuses_image_count_mismatch(tmp_path):
    rng = np.random.default_rng(0)
    t = imu_times(0.0, 0.1)
    imu = simulate_imu(t, (np.zeros((len(t), 3)), np.zeros((len(t), 3))), ImuModel(), rng)
    img = np.zeros((CAM.height, CAM.width), np.uint8)
    with pytest.raises(ValueError, match="2 images for 3 camera stamps"):
        write_euroc(tmp_path / "a", CAM, EPOCH + np.arange(3, dtype=np.int64), iter([img, img]), imu, ImuModel())
    with pytest.raises(ValueError, match="more images than camera stamps"):
        write_euroc(tmp_path / "b", CAM, EPOCH + np.arange(1, dtype=np.int64), iter([img, img]), imu, ImuModel())
    with pytest.raises(ValueError, match="stamps must increase"):
        write_euroc(tmp_path / "c", CAM, np.array([EPOCH, EPOCH], dtype=np.int64), iter([img, img]), imu, ImuModel())
    assert not (tmp_path / "a" / "cam0" / "data.csv").exists()   # a log cut short has no index


def _edit_line(path: Path, line_no: int, fn):
    lines = path.read_text().splitlines()
    lines[line_no - 1] = fn(lines[line_no - 1])
    path.write_text("\n".join(lines) + "\n")


def _one_line(exc) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize("case", ["missing_image", "non_monotonic", "nan_row", "missing_column", "no_unit",
                                  "bad_stamp", "empty_cell", "missing_file", "wrong_size", "gt_quaternion"])
def test_reader_rejects_bad_files(tmp_path, case):
    out, w = _log(tmp_path)
    imu_csv, cam_csv = out / "imu0" / "data.csv", out / "cam0" / "data.csv"
    expect = None
    if case == "missing_image":
        name = f"{w['cam_stamps'][3]}.png"
        (out / "cam0" / "data" / name).unlink()
        expect = (cam_csv, rf"row 5: image data/{name} does not exist")
    elif case == "non_monotonic":
        _edit_line(imu_csv, 10, lambda s: str(w["imu_stamps"][5]) + s[s.index(","):])
        expect = (imu_csv, r"row 10: timestamps are not increasing")
    elif case == "nan_row":
        _edit_line(imu_csv, 7, lambda s: ",".join(s.split(",")[:4] + ["nan"] + s.split(",")[5:]))
        expect = (imu_csv, r"row 7, column a_RS_S_x \[m s\^-2\]: 'nan' is not a finite number")
    elif case == "missing_column":
        lines = imu_csv.read_text().splitlines()
        imu_csv.write_text("\n".join(",".join(line.split(",")[:6]) for line in lines) + "\n")
        expect = (imu_csv, r"column 'a_RS_S_z \[m s\^-2\]' is missing")
    elif case == "no_unit":
        _edit_line(imu_csv, 1, lambda s: s.replace("w_RS_S_y [rad s^-1]", "w_RS_S_y"))
        expect = (imu_csv, r"column w_RS_S_y: no unit")
    elif case == "bad_stamp":
        _edit_line(cam_csv, 3, lambda s: "12.5" + s[s.index(","):])
        expect = (cam_csv, r"row 3: timestamp '12.5' is not an integer of ns")
    elif case == "empty_cell":
        _edit_line(imu_csv, 4, lambda s: ",".join(s.split(",")[:2] + [""] + s.split(",")[3:]))
        expect = (imu_csv, r"row 4, column w_RS_S_y \[rad s\^-1\]: empty")
    elif case == "missing_file":
        (out / "imu0" / "sensor.yaml").unlink()
        expect = (out / "imu0" / "sensor.yaml", r"no such file")
    elif case == "wrong_size":
        first = out / "cam0" / "data" / f"{w['cam_stamps'][0]}.png"
        cv2.imwrite(str(first), np.zeros((10, 10), np.uint8))
        expect = (first, r"image is 10 x 10 but cam0/sensor.yaml says 160 x 128")
    elif case == "gt_quaternion":
        gt_csv = out / "state_groundtruth_estimate0" / "data.csv"
        _edit_line(gt_csv, 6, lambda s: ",".join(s.split(",")[:4] + ["3"] + s.split(",")[5:]))
        expect = (gt_csv, r"row 6: quaternion norm")
    with pytest.raises(TableError) as exc:
        read_euroc(out)
    msg = _one_line(exc)
    path, pattern = expect
    assert msg.startswith(str(path)), msg
    assert re.search(pattern, msg), msg


EUROC_CAM0_YAML = """# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""

EUROC_IMU0_YAML = """#Default imu sensor yaml file
sensor_type: imu
comment: VI-Sensor IMU (ADIS16448)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0,
         0.0, 1.0, 0.0, 0.0,
         0.0, 0.0, 1.0, 0.0,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 200

# inertial sensor noise model parameters (static)
gyroscope_noise_density: 1.6968e-04     # [ rad / s / sqrt(Hz) ]   ( gyro "white noise" )
gyroscope_random_walk: 1.9393e-05       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )
accelerometer_noise_density: 2.0000e-3  # [ m / s^2 / sqrt(Hz) ]   ( accel "white noise" )
accelerometer_random_walk: 3.0000e-3    # [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )
"""


def test_reads_a_log_in_the_genuine_euroc_format(tmp_path):
    """The files exactly as the EuRoC MAV datasets ship them (MH_01_easy's sensor.yaml
    files and headers; tiny stand-in images): a real log reads like a simulated one."""
    mav0 = tmp_path / "MH_01_easy" / "mav0"
    (mav0 / "cam0" / "data").mkdir(parents=True)
    (mav0 / "imu0").mkdir()
    (mav0 / "state_groundtruth_estimate0").mkdir()
    (mav0 / "cam0" / "sensor.yaml").write_text(EUROC_CAM0_YAML)
    (mav0 / "imu0" / "sensor.yaml").write_text(EUROC_IMU0_YAML)
    stamps = [1403636579763555584, 1403636579813555456]
    (mav0 / "cam0" / "data.csv").write_text("#timestamp [ns],filename\n" + "".join(f"{s},{s}.png\n" for s in stamps))
    for s in stamps:
        cv2.imwrite(str(mav0 / "cam0" / "data" / f"{s}.png"), np.zeros((480, 752), np.uint8))
    (mav0 / "imu0" / "data.csv").write_text(
        "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
        "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
        "1403636579758555392,-0.099134701513277898,0.14730578886832138,0.02722713633111154,8.1476917083333333,-0.37592158333333331,-2.4026292499999999\n"
        "1403636579763555584,-0.099134701513277898,0.14032447186034408,0.029321531433504733,8.033280791666666,-0.40861041666666664,-2.4026292499999999\n")
    (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text(
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
        "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
        "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n"
        "1403636580838555648,4.688319,-1.786938,0.783338,0.534108,-0.153029,-0.827383,-0.082152,-0.027876,0.033207,"
        "0.800006,-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593\n")
    log = read_euroc(tmp_path / "MH_01_easy")
    assert (log.camera.width, log.camera.height, log.camera.fx, log.camera.rate_hz) == (752, 480, 458.654, 20.0)
    assert np.isclose(log.camera.p2, 1.76187114e-05) and log.camera.k3 == 0.0
    assert np.isclose(log.T_imu_cam[0, 3], -0.0216401454975)
    assert log.imu_model.accel_noise_density == 2.0e-3 and log.imu_model.rate_hz == 200.0
    assert log.imu.gyro.shape == (2, 3) and np.isclose(log.imu.accel[0, 0], 8.1476917083333333)
    assert log.t0_ns == 1403636579758555392 and np.isclose(log.cam_times_s[0], 0.005000192)
    assert np.isclose(log.groundtruth.T_world_imu[0, 0, 3], 4.688319)


@pytest.mark.parametrize("sensor, edit, message", [
    ("cam0", lambda s: s.replace("intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv\n", ""),
     r"cam0/sensor.yaml: intrinsics: missing required key$"),
    ("cam0", lambda s: s.replace("[458.654, 457.296, 367.215, 248.375]", "[458.654, fast, 367.215, 248.375]"),
     r"cam0/sensor.yaml: intrinsics: expected \[fu, fv, cu, cv\], got \[458.654, 'fast'"),
    ("cam0", lambda s: s.replace("resolution: [752, 480]", "resolution: [752.5, 480]"),
     r"cam0/sensor.yaml: resolution: expected a whole number, got 752.5$"),
    ("cam0", lambda s: s.replace("1.76187114e-05]", "1.76187114e-05, 0.1, 0.2]"),
     r"cam0/sensor.yaml: distortion_coefficients: needs 4 or 5 values \(k1, k2, p1, p2\[, k3\]\)$"),
    ("cam0", lambda s: s.replace("distortion_model: radial-tangential", "distortion_model: equidistant"),
     r"cam0/sensor.yaml: distortion_model: equidistant is not supported \(radial-tangential\)$"),
    ("cam0", lambda s: s.replace("rate_hz: 20", "rate_hz: -20"), r"cam0/sensor.yaml: rate_hz: must be positive, got -20$"),
    ("cam0", lambda s: s.replace("0.0, 0.0, 0.0, 1.0]", "0.0, 0.0, 0.0]"),
     r"cam0/sensor.yaml: T_BS: expected a 4 x 4 matrix \(cols, rows, data\)$"),
    ("cam0", lambda s: s.replace("[0.0148655429818,", "[1.5,"), r"cam0/sensor.yaml: T_BS: not a rigid transform$"),
    ("imu0", lambda s: s.replace("gyroscope_random_walk: 1.9393e-05", "gyroscope_random_walk: many"),
     r"imu0/sensor.yaml: gyroscope_random_walk: expected a number, got 'many'$"),
    ("imu0", lambda s: s.replace("rate_hz: 200\n", ""), r"imu0/sensor.yaml: rate_hz: missing required key$"),
    ("imu0", lambda s: s.replace("0.0, 0.0, 1.0, 0.0,\n", "0.0, 0.0, 1.0, 0.5,\n"),
     r"imu0/sensor.yaml: T_BS: must be the identity \(the IMU is the body frame\)$"),
    ("imu0", lambda s: "%YAML:1.0\n" + s.replace("sensor_type: imu", "model: {gyro_bias_sigma: x}"),
     r"imu0/sensor.yaml: model.gyro_bias_sigma: expected a number, got 'x'$"),
])
def test_sensor_yaml_fields_fail_in_one_line(tmp_path, sensor, edit, message):
    """The sensor.yaml checks (robots.schema.Fields): one line, the file, the field, the reason;
    the unedited EuRoC files read (the %YAML:1.0 line of OpenCV's files is skipped)."""
    from compensation.io.euroc import read_camera_yaml, read_imu_yaml
    path = tmp_path / sensor / "sensor.yaml"
    path.parent.mkdir()
    text = EUROC_CAM0_YAML if sensor == "cam0" else EUROC_IMU0_YAML
    read = read_camera_yaml if sensor == "cam0" else read_imu_yaml
    path.write_text("%YAML:1.0\n" + text)
    assert read(path)[0].rate_hz == (20.0 if sensor == "cam0" else 200.0)
    path.write_text(edit(text))
    with pytest.raises(TableError) as exc:
        read(path)
    assert re.search(message, _one_line(exc)), _one_line(exc)
