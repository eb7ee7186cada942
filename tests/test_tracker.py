"""Laser tracker, joint encoders and clocks: noise against the data sheet, files round trip,
bad files rejected with a one-line message naming the file and the row."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from compensation.cell.clock import DEFAULT_EPOCH_NS, draw_clock
from compensation.cell.encoders import EncoderModel, simulate_encoders
from compensation.io.joint_stream import JointStream, read_joint_stream, write_joint_stream
from compensation.io.measurements import Measurements, read_measurements, write_measurements
from compensation.cell.tracker import TrackerModel
from robots.io import TableError


@pytest.mark.parametrize("distance", [2.0, 6.0])
def test_tracker_noise_matches_the_at960_mpe(distance):
    tracker = TrackerModel()
    rng = np.random.default_rng(int(distance))
    direction = np.array([0.6, -0.64, 0.48])
    p = np.tile(direction / np.linalg.norm(direction) * distance, (20000, 1))
    err = tracker.measure(p, rng) - p
    spec = 0.5 * (15 + 6 * distance) * 1e-6  # 1 sigma per axis = MPE / 2
    std = err.std(axis=0)
    print(f"tracker at {distance} m: std per axis {np.round(std * 1e6, 2)} um, spec {spec * 1e6:.1f} um")
    assert np.all(np.abs(std / spec - 1) < 0.2)
    assert np.all(np.abs(std / spec - 1) < 0.03)  # 20000 samples: a few per cent
    assert np.abs(err.mean(axis=0)).max() < 5 * spec / np.sqrt(len(p))


def test_tracker_static_mode_averages_the_window():
    tracker = TrackerModel(mpe_constant_um=0, mpe_per_m_um=0)
    window = np.stack([np.linspace([1, 2, 0], [1.001, 2, 0], 11)] * 3)  # (3 measurements, 11 samples, 3)
    assert np.allclose(tracker.measure(window, np.random.default_rng(0)), [[1.0005, 2, 0]] * 3)
    far = TrackerModel(origin=np.array([1.0, 2.0, 0.0]))
    assert np.isclose(far.sigma(np.array([1.0, 2.0, 0.0])), 7.5e-6)


def test_tracker_model_from_dict():
    t = TrackerModel.from_dict({"mpe_constant_um": 10, "origin_mm": [0, 0, 1000]})
    assert t.mpe_constant_um == 10 and np.allclose(t.origin, [0, 0, 1])
    with pytest.raises(ValueError, match="tracker.mpe_per_m_um"):
        TrackerModel.from_dict({"mpe_per_m_um": -1})
    with pytest.raises(ValueError, match="tracker.speed"):
        TrackerModel.from_dict({"speed": 1})


def _measurements(n=7, targets=False):
    rng = np.random.default_rng(1)
    return Measurements.from_columns(rng.uniform(-3, 3, (n, 6)), rng.uniform(-3, 3, (n, 3)),
                                     np.array(["tool", "B"] * (n // 2) + ["tool"] * (n % 2)) if targets else None,
                                     id=np.arange(n), t=np.arange(n) * 2.5)


@pytest.mark.parametrize("targets", [False, True])
def test_measurements_round_trip(tmp_path, targets):
    m = _measurements(targets=targets)
    path = tmp_path / "measurements.csv"
    write_measurements(path, m)
    header = path.read_text().splitlines()[0].split(",")
    assert header[:3] == ["id", "t_s", "q1_deg"] and {"x_mm", "y_mm", "z_mm"} <= set(header)
    back = read_measurements(path, n_joints=6)
    assert np.abs(back.q - m.q).max() < 1e-11
    assert np.abs(back.p - m.p).max() < 1e-12
    assert np.array_equal(back.id, m.id) and np.allclose(back.t, m.t)
    assert back.named_targets == targets and (back.target_labels() is None) == (not targets)
    assert "dir1" not in header  # no approach directions given: none written (the reader takes the row order)
    if targets:
        assert list(back.target_labels()) == ["tool", "B"] * 3 + ["tool"]
        assert back.target_names == ("tool", "B") and list(back.target) == [0, 1] * 3 + [0]


def _write(tmp_path, df, name="bad.csv"):
    path = tmp_path / name
    df.to_csv(path, index=False)
    return path


def test_measurements_reader_rejects_bad_files(tmp_path):
    good = pd.DataFrame({"q1_deg": [1.0, 2.0, 3.0], "q2_deg": [0.0, 1.0, 2.0], "x_mm": [1.0, 2, 3],
                         "y_mm": [1.0, 2, 3], "z_mm": [1.0, 2, 3]})
    assert len(read_measurements(_write(tmp_path, good, "good.csv"))) == 3
    cases = [
        (good.drop(columns=["z_mm"]), r"bad.csv: column z_mm is missing"),
        (good.rename(columns={"x_mm": "x"}), r"bad.csv: column x: no unit"),
        (good.rename(columns={"q2_deg": "q2"}), r"bad.csv: column q2: no unit"),
        (good.drop(columns=["q1_deg"]), r"bad.csv: joint column q1_deg is missing"),
        (good.assign(y_mm=[1.0, np.nan, 3.0]), r"bad.csv: row 3: empty or NaN value in y_mm"),
        (good.assign(x_mm=["1", "abc", "3"]), r"bad.csv: row 3, column x_mm: 'abc' is not a number"),
        (good.assign(target=["tool", "", "B"]), r"bad.csv: row 3: empty target name"),
        (good.assign(t_s=[0.0, 2.0, 1.0]), r"bad.csv: row 4: timestamps go backwards"),
    ]
    for df, message in cases:
        with pytest.raises(TableError, match=message) as info:
            read_measurements(_write(tmp_path, df))
        assert "\n" not in str(info.value)
    with pytest.raises(TableError, match="2 joint columns but the robot has 6"):
        read_measurements(_write(tmp_path, good), n_joints=6)
    with pytest.raises(TableError, match="no such file"):
        read_measurements(tmp_path / "missing.csv")


def test_encoders_quantise_to_20_bits():
    enc = EncoderModel()
    assert np.isclose(enc.resolution, 2 * np.pi / 2 ** 20)
    t = enc.sample_times(2.0)
    assert len(t) == 501 and np.allclose(np.diff(t), 1 / 250)
    clock = draw_clock(3)
    stream = simulate_encoders(enc, t, lambda tt: np.stack([np.sin(tt), 0.3 * tt, -tt ** 2], axis=1), clock.stamp_ns)
    err = stream.q - stream.q_cmd
    assert np.abs(err).max() <= 0.5 * enc.resolution + 1e-15
    assert abs(err.std() / (enc.resolution / np.sqrt(12)) - 1) < 0.1  # uniform quantisation noise
    counts = stream.q / enc.resolution
    assert np.allclose(counts, np.round(counts), atol=1e-6)
    assert stream.stamp_ns[0] == DEFAULT_EPOCH_NS and np.all(np.diff(stream.stamp_ns) == 4_000_000)
    lagged = simulate_encoders(EncoderModel(lag_s=0.004), t, lambda tt: np.stack([tt] * 3, axis=1), clock.stamp_ns)
    assert np.allclose(lagged.q[1:, 0], t[:-1], atol=enc.resolution)


def test_joint_stream_round_trip_and_validation(tmp_path):
    enc = EncoderModel()
    t = enc.sample_times(1.0)
    stream = simulate_encoders(enc, t, lambda tt: np.stack([np.cos(tt)] * 6, axis=1), draw_clock(1).stamp_ns)
    path = tmp_path / "joints" / "data.csv"
    write_joint_stream(path, stream)
    assert path.read_text().startswith("#timestamp [ns],q1_rad,")
    back = read_joint_stream(path, n_joints=6)
    assert np.array_equal(back.stamp_ns, stream.stamp_ns)
    assert np.abs(back.q - stream.q).max() < 1e-12 and np.abs(back.q_cmd - stream.q_cmd).max() < 1e-12

    df = pd.read_csv(path)
    deg = df.rename(columns={f"q{i}_rad": f"q{i}_deg" for i in range(1, 7)})
    deg[[f"q{i}_deg" for i in range(1, 7)]] = np.rad2deg(df[[f"q{i}_rad" for i in range(1, 7)]])
    assert np.allclose(read_joint_stream(_write(tmp_path, deg, "deg.csv")).q, stream.q)
    only_measured = df[[c for c in df.columns if not c.startswith("cmd_")]]
    assert read_joint_stream(_write(tmp_path, only_measured, "m.csv")).q_cmd is None

    swapped = df.copy()
    swapped.loc[5, "#timestamp [ns]"] = swapped.loc[3, "#timestamp [ns]"]
    cases = [
        (swapped, r"bad.csv: row 7: timestamps are not increasing"),
        (df.drop(columns=["#timestamp [ns]"]), r"bad.csv: column '#timestamp \[ns\]' is missing"),
        (df.rename(columns={"#timestamp [ns]": "timestamp"}), r"bad.csv: column timestamp: no unit"),
        (df.rename(columns={"q3_rad": "q3"}), r"bad.csv: column q3: no unit"),
        (df.assign(q2_rad=np.where(np.arange(len(df)) == 10, np.nan, df["q2_rad"])), r"bad.csv: row 12: empty or NaN"),
        (df.drop(columns=["q4_rad"]), r"bad.csv: joint column q4_deg is missing"),
    ]
    for bad, message in cases:
        with pytest.raises(TableError, match=message) as info:
            read_joint_stream(_write(tmp_path, bad))
        assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match="increase"):
        write_joint_stream(tmp_path / "x.csv", JointStream(stamp_ns=np.array([2, 1]), q=np.zeros((2, 6))))


def test_camera_clock_offset():
    offsets = np.array([draw_clock(seed).camera_offset_s for seed in range(200)])
    assert np.all(np.abs(offsets) <= 0.005) and offsets.max() > 0.004 and offsets.min() < -0.004
    assert draw_clock(5).camera_offset_s == draw_clock(5).camera_offset_s != draw_clock(6).camera_offset_s
    c = draw_clock(5)
    assert c.timeshift_cam_imu_s == -c.camera_offset_s
    t = np.array([0.0, 1.0])
    assert np.array_equal(c.camera_stamp_ns(t) - c.stamp_ns(t), np.round(np.full(2, c.camera_offset_s * 1e9)))
    assert np.allclose(c.time_s(c.stamp_ns(t)), t)
    assert np.all(np.abs([draw_clock(s, 0.001).camera_offset_s for s in range(20)]) <= 0.001)
