"""Camera + IMU logs in the EuRoC (ASL) layout: the writer the reference cell uses and the
reader every estimator uses, so that a real log plugs in where a simulated one did.

Layout of a log directory (EuRoC's ``mav0``; the reader also accepts its parent)::

    cam0/data.csv          #timestamp [ns],filename
    cam0/data/<ns>.png     8-bit grey images
    cam0/sensor.yaml       intrinsics [fu, fv, cu, cv], radial-tangential distortion,
                           resolution, rate_hz, T_BS (camera -> body = IMU frame)
    imu0/data.csv          #timestamp [ns],w_RS_S_x [rad s^-1],...,a_RS_S_z [m s^-2]
    imu0/sensor.yaml       noise densities and random walks (Kalibr names), rate_hz, T_BS = I
    joints/data.csv        controller joint stream (compensation.cell.encoders), optional
    state_groundtruth_estimate0/data.csv   #timestamp, p_RS_R_x [m], ..., q_RS_w [], ...,
                           v_RS_R_x [m s^-1], ..., b_w_RS_S_x [rad s^-1], ..., b_a_RS_S_x [m s^-2]
                           (the IMU/body pose in the world R), optional

Stamps are integer nanoseconds. The IMU (with the encoders and the tracker) is on the true
clock; the camera's stamps carry its unknown offset (compensation.cell.clock: an image
taken at true time t is stamped t + camera_offset_s). The writer stamps what it is given.

The reader validates and fails with one line naming the file and the row: a missing file
or column, a column without its unit, a timestamp that is not an integer or does not
increase, an empty or NaN cell, an image that does not exist or has the wrong size.
"""
from __future__ import annotations

import dataclasses
import re
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Iterable, Iterator

import cv2
import numpy as np
import pandas as pd
import yaml

from robots.io import TableError, atomic_write_csv, atomic_write_text
from robots.schema import Fields, read_yaml
from robots.transforms import matrix_to_quaternion_wxyz, quaternion_wxyz_to_matrix

from compensation.vision.camera import CameraModel
from compensation.vio.imu_model import ImuData, ImuModel

TIMESTAMP = "#timestamp [ns]"
IMU_COLUMNS = [("w_RS_S_x", "rad s^-1"), ("w_RS_S_y", "rad s^-1"), ("w_RS_S_z", "rad s^-1"),
               ("a_RS_S_x", "m s^-2"), ("a_RS_S_y", "m s^-2"), ("a_RS_S_z", "m s^-2")]
GT_COLUMNS = ([(f"p_RS_R_{a}", "m") for a in "xyz"] + [(f"q_RS_{a}", "") for a in "wxyz"]
              + [(f"v_RS_R_{a}", "m s^-1") for a in "xyz"] + [(f"b_w_RS_S_{a}", "rad s^-1") for a in "xyz"]
              + [(f"b_a_RS_S_{a}", "m s^-2") for a in "xyz"])
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
              cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]  # lossless; 11 ms, 0.64 MB a noisy frame


@dataclass
class GroundTruth:
    """The body (IMU) state in the world frame, EuRoC's state_groundtruth_estimate0."""

    stamps_ns: np.ndarray                # (N,) int64
    T_world_imu: np.ndarray              # (N, 4, 4)
    v_world: np.ndarray | None = None    # (N, 3)
    gyro_bias: np.ndarray | None = None  # (N, 3)
    accel_bias: np.ndarray | None = None


@dataclass
class EurocLog:
    root: Path
    camera: CameraModel
    T_imu_cam: np.ndarray
    cam_stamps_ns: np.ndarray
    image_paths: list[Path]
    imu_model: ImuModel
    imu_stamps_ns: np.ndarray
    imu: ImuData                         # t in s from t0_ns
    t0_ns: int
    joints: object | None = None         # encoders.JointStream
    groundtruth: GroundTruth | None = None
    cam_extras: dict = field(default_factory=dict)
    imu_extras: dict = field(default_factory=dict)

    def time_s(self, stamps_ns) -> np.ndarray:
        """Stamps (ns) to seconds from t0_ns (the first IMU or camera stamp)."""
        return (np.asarray(stamps_ns, dtype=np.int64) - self.t0_ns) * 1e-9

    @property
    def cam_times_s(self) -> np.ndarray:
        return self.time_s(self.cam_stamps_ns)

    def image(self, i: int) -> np.ndarray:
        img = cv2.imread(str(self.image_paths[i]), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise TableError(f"{self.image_paths[i]}: not a readable image")
        return img

    def images(self) -> Iterator[np.ndarray]:
        for i in range(len(self.image_paths)):
            yield self.image(i)

    @property
    def boards(self) -> list:
        from compensation.vision.boards import boards_from_dict  # noqa: PLC0415
        return boards_from_dict(self.cam_extras.get("boards", []))


# ------------------------------------------------------------------------------------
# writing


def boards_layout_source(cam_extras: dict | None) -> str | None:
    """Where a log's board layout comes from (cam0/sensor.yaml ``boards_layout: {source: ...}``):
    "survey" (the poses carry a survey's error: estimate them, the survey a prior), "none", or None
    (not stated: the layout is taken as known)."""
    layout = (cam_extras or {}).get("boards_layout")
    return str(layout.get("source")) if isinstance(layout, dict) and "source" in layout else None


def _matrix_yaml(T: np.ndarray) -> dict:
    return {"cols": 4, "rows": 4, "data": [float(v) for v in np.asarray(T, dtype=float).reshape(-1)]}


def _dump_yaml(path: Path, header: str, data: dict) -> None:
    class _Flow(yaml.SafeDumper):
        pass

    def _list(dumper, value):
        flow = all(not isinstance(v, (dict, list)) for v in value)
        return dumper.represent_sequence("tag:yaml.org,2002:seq", value, flow_style=flow)

    _Flow.add_representer(list, _list)
    atomic_write_text(path, header + yaml.dump(data, Dumper=_Flow, sort_keys=False, width=200))


def write_sensor_yaml(path: Path, header: str, data: dict) -> None:
    """A sensor.yaml (flow-style lists, keys in order), atomically."""
    _dump_yaml(Path(path), header, data)


def camera_sensor_yaml(camera: CameraModel, T_imu_cam: np.ndarray, extras: dict | None = None) -> dict:
    dist = [camera.k1, camera.k2, camera.p1, camera.p2] + ([camera.k3] if camera.k3 != 0.0 else [])
    out = {
        "sensor_type": "camera",
        "comment": "reference cell tool camera (simulated, global shutter)",
        "T_BS": _matrix_yaml(T_imu_cam),
        "rate_hz": float(camera.rate_hz),
        "resolution": [int(camera.width), int(camera.height)],
        "camera_model": "pinhole",
        "intrinsics": [float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)],
        "distortion_model": "radial-tangential",
        "distortion_coefficients": [float(v) for v in dist],
        "image_noise_sigma": float(camera.noise_sigma),
        "shutter": camera.shutter,
    }
    for k, v in (extras or {}).items():
        if k in out:
            raise ValueError(f"cam0/sensor.yaml: extra key {k} would overwrite a sensor field")
        out[k] = v
    return out


def imu_sensor_yaml(model: ImuModel, extras: dict | None = None) -> dict:
    out = {
        "sensor_type": "imu",
        "comment": "reference cell tool IMU (simulated, ADIS16448 class)",
        "T_BS": _matrix_yaml(np.eye(4)),
        "rate_hz": float(model.rate_hz),
        "gyroscope_noise_density": float(model.gyro_noise_density),
        "gyroscope_random_walk": float(model.gyro_random_walk),
        "accelerometer_noise_density": float(model.accel_noise_density),
        "accelerometer_random_walk": float(model.accel_random_walk),
        "model": {k: float(v) for k, v in model.to_dict().items()},
    }
    for k, v in (extras or {}).items():
        if k in out:
            raise ValueError(f"imu0/sensor.yaml: extra key {k} would overwrite a sensor field")
        out[k] = v
    return out


def _check_stamps(stamps: np.ndarray, what: str) -> np.ndarray:
    stamps = np.asarray(stamps)
    if not np.issubdtype(stamps.dtype, np.integer):
        raise ValueError(f"{what}: stamps must be integer nanoseconds")
    stamps = stamps.astype(np.int64)
    if stamps.size > 1 and np.any(np.diff(stamps) <= 0):
        raise ValueError(f"{what}: stamps must increase")
    return stamps


def write_images(data_dir: Path, stamps_ns: np.ndarray | None, images: Iterable[np.ndarray],
                 workers: int = 2, progress=None) -> list[str]:
    """Stream images to data_dir/<stamp>.png as they come (bounded memory: at most
    2 x workers frames in flight, encoded on worker threads). Returns the file names.
    stamps_ns None: as many images as come, named 0.png, 1.png, ... (stamps not known yet)."""
    data_dir.mkdir(parents=True, exist_ok=True)
    for old in data_dir.glob("*.png"):
        old.unlink()
    running = stamps_ns is None
    names = [] if running else [f"{int(s)}.png" for s in stamps_ns]
    pending: deque = deque()

    def _write(path: Path, img: np.ndarray) -> None:
        if not cv2.imwrite(str(path), img, PNG_PARAMS):
            raise OSError(f"{path}: could not write the image")

    n = 0
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for img in images:
            if running:
                names.append(f"{n}.png")
            if n >= len(names):
                raise ValueError(f"write_euroc: more images than camera stamps ({len(names)})")
            img = np.asarray(img)
            if img.dtype != np.uint8 or img.ndim != 2:
                raise ValueError(f"write_euroc: image {n} is not a single-channel uint8 image")
            pending.append(pool.submit(_write, data_dir / names[n], img))
            n += 1
            while len(pending) > 2 * max(1, workers):
                pending.popleft().result()
            if progress is not None:
                progress(n)
        while pending:
            pending.popleft().result()
    if n != len(names):
        raise ValueError(f"write_euroc: {n} images for {len(names)} camera stamps")
    return names


def write_imu_csv(path: Path, stamps_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> None:
    """imu0/data.csv (stamps in ns, gyro rad/s, specific force m/s^2), atomically."""
    data = {TIMESTAMP: _check_stamps(stamps_ns, "imu")}
    for k, (name, unit) in enumerate(IMU_COLUMNS):
        data[f"{name} [{unit}]"] = np.asarray(gyro if k < 3 else accel, dtype=float)[:, k % 3]
    atomic_write_csv(pd.DataFrame(data), Path(path), float_format="%.12g")


def write_camera_csv(path: Path, stamps_ns: np.ndarray, names: list[str]) -> None:
    """cam0/data.csv (the image index: stamps in ns, file names under cam0/data/), atomically."""
    atomic_write_csv(pd.DataFrame({TIMESTAMP: _check_stamps(stamps_ns, "camera"), "filename": names}), Path(path))


def write_euroc(out_dir: str | Path, camera: CameraModel, cam_stamps_ns: np.ndarray, images: Iterable[np.ndarray],
                imu: ImuData, imu_model: ImuModel, imu_stamps_ns: np.ndarray | None = None,
                T_imu_cam: np.ndarray | None = None, joints=None, groundtruth: GroundTruth | None = None,
                extras: dict | None = None, imu_extras: dict | None = None, workers: int = 2,
                progress=None) -> Path:
    """Write a camera + IMU (+ joints, + ground truth) log in the EuRoC layout.

    images: an iterable (a generator, e.g. camera.render_frames) streamed to disk, one per
    camera stamp. imu_stamps_ns defaults to round(imu.t * 1e9). joints: an
    encoders.JointStream. extras: more keys for cam0/sensor.yaml (e.g. boards, truth of the
    time offset), imu_extras likewise for imu0/sensor.yaml. The data.csv files are written
    atomically after their data, so a log cut short has no cam0/data.csv."""
    from compensation.io.joint_stream import write_joint_stream  # noqa: PLC0415

    out = Path(out_dir)
    cam_stamps = _check_stamps(cam_stamps_ns, "camera")
    imu_stamps = _check_stamps(np.round(np.asarray(imu.t) * 1e9).astype(np.int64)
                               if imu_stamps_ns is None else imu_stamps_ns, "imu")
    if len(imu_stamps) != len(imu.t):
        raise ValueError("write_euroc: one IMU stamp per IMU sample")
    T_imu_cam = np.eye(4) if T_imu_cam is None else np.asarray(T_imu_cam, dtype=float)

    # imu0
    write_imu_csv(out / "imu0" / "data.csv", imu_stamps, imu.gyro, imu.accel)
    _dump_yaml(out / "imu0" / "sensor.yaml", "# IMU of the reference cell (EuRoC / Kalibr fields)\n",
               imu_sensor_yaml(imu_model, imu_extras))
    # joints
    if joints is not None:
        write_joint_stream(out / "joints" / "data.csv", joints)
    # ground truth
    if groundtruth is not None:
        gt = groundtruth
        st = _check_stamps(gt.stamps_ns, "ground truth")
        T = np.asarray(gt.T_world_imu, dtype=float)
        n = len(st)
        v = np.zeros((n, 3)) if gt.v_world is None else np.asarray(gt.v_world, float)
        bw, ba = gt.gyro_bias, gt.accel_bias
        if bw is None and imu.gyro_bias is not None:
            bw = np.stack([np.interp(st, imu_stamps, imu.gyro_bias[:, i]) for i in range(3)], axis=1)
        if ba is None and imu.accel_bias is not None:
            ba = np.stack([np.interp(st, imu_stamps, imu.accel_bias[:, i]) for i in range(3)], axis=1)
        bw = np.zeros((n, 3)) if bw is None else np.asarray(bw, float)
        ba = np.zeros((n, 3)) if ba is None else np.asarray(ba, float)
        q = matrix_to_quaternion_wxyz(T[:, :3, :3])
        values = np.concatenate([T[:, :3, 3], q, v, bw, ba], axis=1)
        cols = {"#timestamp": st}
        for k, (name, unit) in enumerate(GT_COLUMNS):
            cols[f"{name} [{unit}]"] = values[:, k]
        atomic_write_csv(pd.DataFrame(cols), out / "state_groundtruth_estimate0" / "data.csv", float_format="%.12g")
    # cam0: images stream first, then the index
    _dump_yaml(out / "cam0" / "sensor.yaml", "# Camera of the reference cell (EuRoC fields plus extras)\n",
               camera_sensor_yaml(camera, T_imu_cam, extras))
    names = write_images(out / "cam0" / "data", cam_stamps, images, workers, progress)
    write_camera_csv(out / "cam0" / "data.csv", cam_stamps, names)
    return out


# ------------------------------------------------------------------------------------
# reading

_NAME = re.compile(r"^\s*#?\s*([A-Za-z0-9_]+)\s*(?:\[(.*)\])?\s*$")
_INT = re.compile(r"^-?\d+$")


def _columns(path: Path, df: pd.DataFrame) -> dict[str, tuple[str, str | None]]:
    out = {}
    for c in df.columns:
        m = _NAME.match(str(c))
        if not m:
            raise TableError(f"{path}: column '{c}' is not a EuRoC column (name [unit])")
        out[m.group(1)] = (c, None if m.group(2) is None else m.group(2).strip())
    return out


def read_euroc_csv(path: Path, required: list[tuple[str, str]], text: tuple[str, ...] = ()):
    """A EuRoC CSV: (stamps int64 (N,), {name: float array}, {name: str array}), validated."""
    path = Path(path)
    if not path.exists():
        raise TableError(f"{path}: no such file")
    try:
        df = pd.read_csv(path, dtype=str, skipinitialspace=True, keep_default_na=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise TableError(f"{path}: not a readable CSV table ({str(exc).splitlines()[0]})") from None
    cols = _columns(path, df)
    if "timestamp" not in cols:
        raise TableError(f"{path}: column '#timestamp [ns]' is missing")
    if cols["timestamp"][1] not in (None, "ns"):
        raise TableError(f"{path}: column {cols['timestamp'][0]}: timestamps must be in [ns]")
    if df.empty:
        raise TableError(f"{path}: the table has no rows")
    raw = df[cols["timestamp"][0]].str.strip()
    bad = ~raw.str.fullmatch(_INT.pattern)
    if bad.any():
        i = int(np.nonzero(bad.to_numpy())[0][0])
        what = "empty" if raw.iloc[i] == "" else f"'{raw.iloc[i]}' is not an integer of ns"
        raise TableError(f"{path}: row {i + 2}: timestamp {what}")
    stamps = np.array([int(s) for s in raw], dtype=np.int64)
    back = np.nonzero(np.diff(stamps) <= 0)[0]
    if back.size:
        i = int(back[0])
        raise TableError(f"{path}: row {i + 3}: timestamps are not increasing ({stamps[i + 1]} after {stamps[i]})")
    values = {}
    for name, unit in required:
        if name not in cols:
            label = f"{name} [{unit}]" if unit else f"{name} []"
            raise TableError(f"{path}: column '{label}' is missing")
        col, got = cols[name]
        if got is None:
            raise TableError(f"{path}: column {col}: no unit (name it '{name} [{unit}]')")
        if got != unit:
            raise TableError(f"{path}: column {col}: unit [{got}] is not [{unit}]")
        v = pd.to_numeric(df[col].str.strip().replace("", "nan"), errors="coerce").to_numpy(dtype=float)
        nan = ~np.isfinite(v)
        if nan.any():
            i = int(np.nonzero(nan)[0][0])
            cell = df[col].iloc[i].strip()
            what = "empty" if cell == "" else f"'{cell}' is not a finite number"
            raise TableError(f"{path}: row {i + 2}, column {col}: {what}")
        values[name] = v
    strings = {}
    for name in text:
        if name not in cols:
            raise TableError(f"{path}: column '{name}' is missing")
        s = df[cols[name][0]].str.strip()
        empty = (s == "").to_numpy()
        if empty.any():
            raise TableError(f"{path}: row {int(np.nonzero(empty)[0][0]) + 2}, column {name}: empty")
        strings[name] = s.to_numpy()
    return stamps, values, strings


def _load_yaml(path: Path) -> tuple[dict, Fields]:
    """A sensor.yaml's fields and the checks that name the file (robots.schema)."""
    data = read_yaml(path, TableError)
    if not isinstance(data, dict):
        raise TableError(f"{path}: expected a mapping of sensor fields")
    return data, Fields(str(path), TableError)


def _need(f: Fields, d: dict, key: str):
    if key not in d:
        f.fail(key, "missing required key")
    return d[key]


def _matrix(f: Fields, d: dict, key: str = "T_BS") -> np.ndarray:
    """A 4 x 4 rigid transform in OpenCV's matrix form (cols, rows, data) or as a list; identity when absent."""
    m = d.get(key)
    if m is None:
        return np.eye(4)
    data = m.get("data") if isinstance(m, dict) else m
    try:
        T = np.asarray(data, dtype=float).reshape(4, 4)
    except (TypeError, ValueError):
        f.fail(key, "expected a 4 x 4 matrix (cols, rows, data)")
    if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) or not np.allclose(T[3], [0, 0, 0, 1]):
        f.fail(key, "not a rigid transform")
    return T


def read_camera_yaml(path: Path) -> tuple[CameraModel, np.ndarray, dict]:
    d, f = _load_yaml(path)
    fu, fv, cu, cv = f.vector(_need(f, d, "intrinsics"), 4, "intrinsics", "[fu, fv, cu, cv]")
    resolution = _need(f, d, "resolution")
    f.vector(resolution, 2, "resolution", "[width, height] in pixels")
    w, h = (f.number(v, "resolution", integer=True, positive=True) for v in resolution)
    dist = _need(f, d, "distortion_coefficients")
    if not (isinstance(dist, (list, tuple)) and len(dist) in (4, 5)):
        f.fail("distortion_coefficients", "needs 4 or 5 values (k1, k2, p1, p2[, k3])")
    dist = f.vector(dist, len(dist), "distortion_coefficients", "4 or 5 numbers (k1, k2, p1, p2[, k3])")
    model = d.get("distortion_model", "radial-tangential")
    if model not in ("radial-tangential", "radtan", "plumb_bob"):
        f.fail("distortion_model", f"{model} is not supported (radial-tangential)")
    if d.get("camera_model", "pinhole") != "pinhole":
        f.fail("camera_model", f"{d.get('camera_model')} is not supported (pinhole)")
    try:
        cam = CameraModel(width=w, height=h, fx=float(fu), fy=float(fv), cx=float(cu), cy=float(cv), k1=float(dist[0]),
                          k2=float(dist[1]), p1=float(dist[2]), p2=float(dist[3]),
                          k3=float(dist[4]) if len(dist) == 5 else 0.0,
                          rate_hz=f.number(d.get("rate_hz", 100.0), "rate_hz", positive=True),
                          noise_sigma=f.number(d.get("image_noise_sigma", 2.0), "image_noise_sigma", minimum=0),
                          shutter=str(d.get("shutter", "global")))
    except ValueError as exc:
        raise TableError(f"{path}: {exc}") from None
    known = set(camera_sensor_yaml(cam, np.eye(4)))
    return cam, _matrix(f, d), {k: v for k, v in d.items() if k not in known}


def read_imu_yaml(path: Path) -> tuple[ImuModel, dict]:
    d, f = _load_yaml(path)
    fields_ = dict(f.mapping(d.get("model"), "model", [x.name for x in dataclasses.fields(ImuModel)]))
    mapping = {"rate_hz": "rate_hz", "gyroscope_noise_density": "gyro_noise_density",
               "gyroscope_random_walk": "gyro_random_walk", "accelerometer_noise_density": "accel_noise_density",
               "accelerometer_random_walk": "accel_random_walk"}
    for src, dst in mapping.items():
        fields_[dst] = f.number(_need(f, d, src), src, positive=src == "rate_hz", minimum=0)
    for key, value in fields_.items():
        if key not in mapping.values():
            fields_[key] = f.number(value, f"model.{key}")
    try:
        model = ImuModel.from_dict(fields_)
    except (TypeError, ValueError) as exc:
        raise TableError(f"{path}: {exc}") from None
    T = _matrix(f, d)
    if not np.allclose(T, np.eye(4), atol=1e-9):
        f.fail("T_BS", "must be the identity (the IMU is the body frame)")
    known = set(imu_sensor_yaml(model))
    return model, {k: v for k, v in d.items() if k not in known}


def read_euroc(log_dir: str | Path, check_images: bool = True) -> EurocLog:
    """Read and validate a EuRoC-layout log (the mav0 directory or its parent)."""
    from compensation.io.joint_stream import read_joint_stream  # noqa: PLC0415

    root = Path(log_dir)
    if not root.exists():
        raise TableError(f"{root}: no such directory")
    if not (root / "cam0").exists() and (root / "mav0").exists():
        root = root / "mav0"
    camera, T_imu_cam, cam_extras = read_camera_yaml(root / "cam0" / "sensor.yaml")
    imu_model, imu_extras = read_imu_yaml(root / "imu0" / "sensor.yaml")

    cam_csv = root / "cam0" / "data.csv"
    cam_stamps, _, text = read_euroc_csv(cam_csv, [], ("filename",))
    paths = [root / "cam0" / "data" / name for name in text["filename"]]
    if check_images and not (root / "cam0" / "corners.csv").exists():  # detections given: images optional
        for i, p in enumerate(paths):
            if not p.is_file():
                raise TableError(f"{cam_csv}: row {i + 2}: image data/{p.name} does not exist")
        if paths:
            img = cv2.imread(str(paths[0]), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise TableError(f"{paths[0]}: not a readable image")
            if img.shape[:2] != (camera.height, camera.width):
                raise TableError(f"{paths[0]}: image is {img.shape[1]} x {img.shape[0]} but cam0/sensor.yaml "
                                 f"says {camera.width} x {camera.height}")

    imu_csv = root / "imu0" / "data.csv"
    imu_stamps, v, _ = read_euroc_csv(imu_csv, IMU_COLUMNS)
    gyro = np.stack([v[n] for n, _ in IMU_COLUMNS[:3]], axis=1)
    accel = np.stack([v[n] for n, _ in IMU_COLUMNS[3:]], axis=1)
    t0 = int(min(imu_stamps[0], cam_stamps[0]))
    sat = (np.abs(gyro) >= imu_model.gyro_range).any(axis=1) | (np.abs(accel) >= imu_model.accel_range).any(axis=1)
    imu = ImuData((imu_stamps - t0) * 1e-9, gyro, accel, None, None, sat)

    joints = None
    if (root / "joints" / "data.csv").exists():
        joints = read_joint_stream(root / "joints" / "data.csv")

    gt = None
    gt_csv = root / "state_groundtruth_estimate0" / "data.csv"
    if gt_csv.exists():
        st, g, _ = read_euroc_csv(gt_csv, GT_COLUMNS)
        q = np.stack([g[f"q_RS_{a}"] for a in "wxyz"], axis=1)
        norm = np.linalg.norm(q, axis=1)
        bad = np.nonzero(np.abs(norm - 1.0) > 1e-4)[0]  # files carry ~6 digits
        if bad.size:
            raise TableError(f"{gt_csv}: row {bad[0] + 2}: quaternion norm {norm[bad[0]]:.6f} is not 1")
        T = np.zeros((len(st), 4, 4))
        T[:, :3, :3] = quaternion_wxyz_to_matrix(q / norm[:, None])
        T[:, :3, 3] = np.stack([g[f"p_RS_R_{a}"] for a in "xyz"], axis=1)
        T[:, 3, 3] = 1.0
        gt = GroundTruth(st, T, np.stack([g[f"v_RS_R_{a}"] for a in "xyz"], axis=1),
                         np.stack([g[f"b_w_RS_S_{a}"] for a in "xyz"], axis=1),
                         np.stack([g[f"b_a_RS_S_{a}"] for a in "xyz"], axis=1))
    return EurocLog(root, camera, T_imu_cam, cam_stamps, paths, imu_model, imu_stamps, imu, t0, joints, gt,
                    cam_extras, imu_extras)
