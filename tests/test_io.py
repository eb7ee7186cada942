"""Unit-carrying table columns: accepted units, refused columns, one-line errors."""
import numpy as np
import pytest

from robots.io import TableError, joint_angles, lengths, quaternions, read_table, times


def csv(tmp_path, text, name="t.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_degrees_and_radians(tmp_path):
    p = csv(tmp_path, "q1_deg,q2_rad\n90,1.5\n")
    q = joint_angles(read_table(p), p)
    np.testing.assert_allclose(q, [[np.pi / 2, 1.5]])


def test_millimetres_and_metres(tmp_path):
    p = csv(tmp_path, "x_mm,y_m,z_mm\n1000,2,3000\n")
    np.testing.assert_allclose(lengths(read_table(p), path=p), [[1.0, 2.0, 3.0]])


@pytest.mark.parametrize("text, message", [
    ("q1,q2_deg\n1,2\n", "column q1: no unit"),
    ("q1_deg,q3_deg\n1,2\n", "joint column q2_deg is missing"),
    ("q1_grad\n1\n", "unknown angle unit 'grad'"),
])
def test_bad_joint_columns(tmp_path, text, message):
    p = csv(tmp_path, text)
    with pytest.raises(TableError, match=message):
        joint_angles(read_table(p), p)


def test_position_without_unit(tmp_path):
    p = csv(tmp_path, "x,y_mm,z_mm\n1,2,3\n")
    with pytest.raises(TableError, match="column x: no unit"):
        lengths(read_table(p), path=p)


def test_nan_row_is_named(tmp_path):
    p = csv(tmp_path, "q1_deg,x_mm\n1,2\n3,\n")
    with pytest.raises(TableError, match=r"row 3: empty or NaN value in x_mm"):
        read_table(p)


def test_text_in_number_column(tmp_path):
    p = csv(tmp_path, "q1_deg\n1\nabc\n")
    with pytest.raises(TableError, match=r"row 3, column q1_deg: 'abc' is not a number"):
        read_table(p)


def test_timestamps_must_increase(tmp_path):
    p = csv(tmp_path, "t_s,q1_deg\n0,1\n0.1,1\n0.05,1\n")
    with pytest.raises(TableError, match="row 4: timestamps are not increasing"):
        times(read_table(p), p)


def test_quaternion_norm_checked(tmp_path):
    p = csv(tmp_path, "qw,qx,qy,qz\n1,0,0,0\n0.5,0,0,0\n")
    with pytest.raises(TableError, match="row 3: quaternion norm"):
        quaternions(read_table(p), p)


def test_missing_file(tmp_path):
    with pytest.raises(TableError, match="no such file"):
        read_table(tmp_path / "nope.csv")


def test_atomic_writes_text_and_bytes(tmp_path, monkeypatch):
    import os

    from robots.io import atomic_write_bytes, atomic_write_text

    png = tmp_path / "sub" / "f.png"
    atomic_write_bytes(png, b"\x89PNG\r\n\x1a\n\x00\xff")
    assert png.read_bytes() == b"\x89PNG\r\n\x1a\n\x00\xff"
    umask = os.umask(0)
    os.umask(umask)
    assert png.stat().st_mode & 0o777 == 0o666 & ~umask  # readable by others, like the text outputs
    atomic_write_text(tmp_path / "t.txt", "old")

    def broken(*args):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError):
        atomic_write_bytes(tmp_path / "t.txt", b"new")
    assert (tmp_path / "t.txt").read_text() == "old"  # the old file stays whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sub", "t.txt"]  # no temporary file left
