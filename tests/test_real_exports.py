"""Real exports onto our measurements table (compensation/io/real_exports.py, `compensate import`)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from compensation.cli import cli
from compensation.io.real_exports import MappingError, import_export, parse_mapping
from compensation.io.measurements import read_measurements
from robots.io import TableError

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "ipa-robot-accuracy"
MAPPING = {
    "format": {"separator": ";", "decimal": ","},
    "columns": {**{f"q{i + 1}_rad": f"j{i + 1}" for i in range(6)}, "x_mm": "mx", "y_mm": "my", "z_mm": "mz",
                "x_std_mm": "sx", "y_std_mm": "sy", "z_std_mm": "sz", "temperature_c": "temp"},
    "orientation": {"euler": {"sequence": "XYZ", "unit": "deg", "columns": ["rx", "ry", "rz"]},
                    "std": {"unit": "deg", "columns": ["srx", "sry", "srz"]}},
    "station": "C",
}
HEADER = "Timestamp;j1;j2;j3;j4;j5;j6;temp;mx;sx;my;sy;mz;sz;rx;srx;ry;sry;rz;srz"


def _row(q, p, e, temp="21,5", std="0,01"):
    fmt = lambda v: f"{v}".replace(".", ",")  # noqa: E731
    return ";".join(["2,02011E+13"] + [fmt(v) for v in q] + [temp] +
                    [x for v in p for x in (fmt(v), std)][:6] + [x for v in e for x in (fmt(v), std)])


def _export(tmp_path, rows):
    f = tmp_path / "export.csv"
    f.write_text("\n".join([HEADER] + rows) + "\n")
    return f


def test_european_export_with_euler_angles_becomes_our_table(tmp_path):
    q = [-3.14159, -1.5708, 0.5, -1.5708, 0.25, 0.0]
    e = [-90.179563, -20.112975, -90.157388]
    f = _export(tmp_path, [_row(q, [383.97123, -3240.7562, 201.72621], e),
                           _row(q, [1.5, 2.5, 3.5], [10.0, 20.0, 30.0], temp="22")])
    df = import_export(f, parse_mapping(MAPPING))
    assert list(df.columns[:9]) == [f"q{i}_deg" for i in range(1, 7)] + ["x_mm", "y_mm", "z_mm"]
    np.testing.assert_allclose(df[[f"q{i}_deg" for i in range(1, 7)]].to_numpy()[0], np.rad2deg(q), atol=1e-9)
    np.testing.assert_allclose(df[["x_mm", "y_mm", "z_mm"]].to_numpy()[0], [383.97123, -3240.7562, 201.72621])
    # intrinsic XYZ: R = Rx(a) Ry(b) Rz(c)
    R = Rotation.from_quat(df[["qx", "qy", "qz", "qw"]].to_numpy()[1]).as_matrix()
    a, b, c = np.deg2rad([10.0, 20.0, 30.0])
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    Rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    np.testing.assert_allclose(R, Rx @ Ry @ Rz, atol=1e-12)
    assert df["temperature_c"].tolist() == [21.5, 22.0]
    assert df["x_std_mm"].tolist() == [0.01, 0.01] and df["rz_std_deg"].tolist() == [0.01, 0.01]
    assert set(df["station"]) == {"C"}
    # and our reader takes it back, in SI
    out = tmp_path / "m.csv"
    df.to_csv(out, index=False)
    m = read_measurements(out, 6)
    np.testing.assert_allclose(m.q[0], q, atol=1e-12)
    np.testing.assert_allclose(m.position_std[0], [1e-5] * 3)
    np.testing.assert_allclose(m.orientation_std[0], np.deg2rad([0.01] * 3))
    assert list(m.station_labels()) == ["C", "C"] and m.station_names == ("C",)


@pytest.mark.parametrize("change, message", [
    (lambda m: m["columns"].update({"x_mm": "nope"}), "no column 'nope' (mapped to x_mm"),
    (lambda m: m["columns"].update({"q7": "j1"}), "columns.q7: not one of our columns"),
    (lambda m: m["orientation"]["euler"].update({"sequence": "XXY"}), "not an Euler sequence"),
    (lambda m: m["columns"].pop("z_mm"), "no position column z_mm"),
])
def test_mapping_errors_are_one_line_and_name_the_key(tmp_path, change, message):
    import copy
    m = copy.deepcopy(MAPPING)
    change(m)
    f = _export(tmp_path, [_row([0.1] * 6, [1, 2, 3], [1, 2, 3])])
    with pytest.raises((MappingError, TableError)) as exc:
        import_export(f, parse_mapping(m))
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_bad_cell_names_file_row_and_column(tmp_path):
    rows = [_row([0.1] * 6, [1, 2, 3], [1, 2, 3]), _row([0.1] * 6, [1, 2, 3], [1, 2, 3]).replace(";0,1;", ";abc;", 1)]
    f = _export(tmp_path, rows)
    with pytest.raises(TableError, match=r"export.csv: row 3, column j1: 'abc' is not a number"):
        import_export(f, parse_mapping(MAPPING))
    f = _export(tmp_path, [_row([0.1] * 6, [1, 2, 3], [1, 2, 3], std="0")])
    with pytest.raises(TableError, match=r"row 2, column sx: standard deviation 0 is not positive"):
        import_export(f, parse_mapping(MAPPING))


def test_semicolon_file_without_mapping_gets_a_hint(tmp_path):
    f = _export(tmp_path, [_row([0.1] * 6, [1, 2, 3], [1, 2, 3])])
    with pytest.raises(TableError, match=r"separated by ';'.*compensate import --mapping"):
        read_measurements(f, 6)


@pytest.mark.skipif(not DATA.exists(), reason=f"real data not found at {DATA}")
def test_cli_imports_the_ipa_ur10_export(tmp_path):
    out = tmp_path / "D.csv"
    res = CliRunner().invoke(cli, ["import", "--mapping", str(ROOT / "docs" / "mappings" / "ipa_ur10.yaml"),
                                   "--input", str(DATA / "Series_D" / "measurements_iso_cubes.csv"),
                                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "wrote 632 rows" in res.output
    m = read_measurements(out, 6)
    assert m.q.shape == (632, 6) and m.orientation.shape == (632, 3, 3)
    # first row of the file: shoulder_pan 0,934319 rad, measurement_x 2336,7643 mm, 20,74250031 deg C
    assert m.q[0, 0] == pytest.approx(0.934319)
    assert m.p[0, 0] == pytest.approx(2.3367643)
    assert m.temperature[0] == pytest.approx(20.7425, abs=1e-4)
