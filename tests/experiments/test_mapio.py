"""ROS map files and TUM trajectories: round trips, conventions, and every bad input."""

import math

import cv2
import numpy as np
import pytest

from experiments.errors import UserError
from experiments.io.mapio import OccupancyMap, load_map, save_map
from experiments.io.tum import read_tum, write_tum

GOOD = dict(image="m.pgm", resolution=0.05, origin="[1.0, -2.0, 0.0]", negate=0,
            occupied_thresh=0.65, free_thresh=0.196)


def _write_yaml(path, **fields):
    path.write_text("".join(f"{k}: {v}\n" for k, v in fields.items()))
    return path


def _write_pgm(path, pix):
    rows, cols = pix.shape
    path.write_bytes(f"P5\n{cols} {rows}\n255\n".encode() + pix.astype(np.uint8).tobytes())


def test_trinary_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    occ = rng.choice([0.0, 1.0, np.nan], size=(23, 31))
    yaml_path = save_map(tmp_path / "a", occ, 0.02, (0.5, -1.25))
    assert yaml_path.name == "a.yaml" and (tmp_path / "a.pgm").is_file()
    m = load_map(yaml_path)
    ref = OccupancyMap(occ, 0.02, (0.5, -1.25, 0.0))
    assert m.equals(ref)
    assert m.shape == (23, 31)
    assert m.source == str(yaml_path)


def test_scale_round_trip_of_quantised_probabilities(tmp_path):
    rng = np.random.default_rng(1)
    occ = rng.integers(0, 256, size=(10, 12)) / 255.0
    m = load_map(save_map(tmp_path / "s.yaml", occ, 0.1, (0, 0, 0), mode="scale"))
    assert m.mode == "scale"
    assert np.allclose(m.occupancy, occ, rtol=0, atol=1e-12)


def test_bool_input_and_masks(tmp_path):
    occ = np.zeros((5, 6), dtype=bool)
    occ[2, 3] = True
    m = load_map(save_map(tmp_path / "b", occ, 0.02))
    assert np.array_equal(m.occupied_mask(), occ)
    assert np.array_equal(m.free_mask(), ~occ)
    assert not m.unknown_mask().any()


def test_row_zero_is_lowest_y_and_pixel_semantics(tmp_path):
    # Image rows top to bottom: black, grey(205, unknown), white. So in our grid row 0
    # (lowest y) is free, row 2 (highest y) occupied.
    pix = np.array([[0, 0], [205, 205], [254, 255]])
    _write_pgm(tmp_path / "m.pgm", pix)
    m = load_map(_write_yaml(tmp_path / "m.yaml", **GOOD))
    assert m.resolution == 0.05 and m.origin == (1.0, -2.0, 0.0)
    assert np.array_equal(m.occupancy[0], [0.0, 0.0])
    assert np.all(np.isnan(m.occupancy[1]))
    assert np.array_equal(m.occupancy[2], [1.0, 1.0])
    # negate: 1 swaps the meaning of black and white.
    m2 = load_map(_write_yaml(tmp_path / "n.yaml", **{**GOOD, "negate": 1}))
    assert np.array_equal(m2.occupancy[0], [1.0, 1.0])
    assert np.array_equal(m2.occupancy[2], [0.0, 0.0])


def test_png_colour_image_is_averaged(tmp_path):
    img = np.zeros((2, 3, 3), dtype=np.uint8)
    img[0] = 255  # top row white -> free
    img[1, :, 0] = 255  # bottom row: mean 85 -> p = 0.667 > 0.65 -> occupied
    assert cv2.imwrite(str(tmp_path / "c.png"), img)
    m = load_map(_write_yaml(tmp_path / "c.yaml", **{**GOOD, "image": "c.png"}))
    assert np.array_equal(m.occupancy, [[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])


def test_absolute_image_path_and_raw_mode(tmp_path):
    _write_pgm(tmp_path / "r.pgm", np.array([[0, 50, 100, 255]]))
    sub = tmp_path / "sub"
    sub.mkdir()
    m = load_map(_write_yaml(sub / "r.yaml", **{**GOOD, "image": str(tmp_path / "r.pgm"),
                                                "mode": "raw"}))
    assert np.allclose(m.occupancy[0, :3], [0.0, 0.5, 1.0]) and np.isnan(m.occupancy[0, 3])


@pytest.mark.parametrize("field", ["image", "resolution", "origin", "negate", "occupied_thresh",
                                   "free_thresh"])
def test_missing_field(tmp_path, field):
    _write_pgm(tmp_path / "m.pgm", np.zeros((2, 2)))
    fields = {k: v for k, v in GOOD.items() if k != field}
    path = _write_yaml(tmp_path / "m.yaml", **fields)
    with pytest.raises(UserError, match=rf"^{path}: missing field\(s\) {field}$"):
        load_map(path)


@pytest.mark.parametrize("override, message", [
    ({"resolution": 0}, "resolution must be > 0"),
    ({"resolution": -0.05}, "resolution must be > 0"),
    ({"resolution": "abc"}, "'resolution' must be a number"),
    ({"origin": "[0, 0]"}, "origin must be a list"),
    ({"origin": "[0, 0, 0.5]"}, "origin yaw must be 0"),
    ({"negate": 2}, "negate must be 0 or 1"),
    ({"free_thresh": 0.7}, "free_thresh .* must be below occupied_thresh"),
    ({"occupied_thresh": 1.5}, "must lie in \\[0, 1\\]"),
    ({"mode": "fancy"}, "mode must be one of"),
    ({"image": "nope.pgm"}, "image file .*nope.pgm not found"),
    ({"image": "junk.pgm"}, "could not be loaded as an image"),
])
def test_bad_values(tmp_path, override, message):
    _write_pgm(tmp_path / "m.pgm", np.zeros((2, 2)))
    (tmp_path / "junk.pgm").write_bytes(b"this is not an image")
    path = _write_yaml(tmp_path / "m.yaml", **{**GOOD, **override})
    with pytest.raises(UserError, match=message) as info:
        load_map(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg


def test_missing_file_bad_yaml_and_not_a_mapping(tmp_path):
    with pytest.raises(UserError, match="map file not found"):
        load_map(tmp_path / "none.yaml")
    (tmp_path / "bad.yaml").write_text("image: [unclosed\n")
    with pytest.raises(UserError, match="not valid YAML"):
        load_map(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(UserError, match="expected a YAML mapping"):
        load_map(tmp_path / "list.yaml")


def test_save_map_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        save_map(tmp_path / "x", np.full((2, 2), 1.5), 0.02)
    with pytest.raises(ValueError, match="resolution"):
        save_map(tmp_path / "x", np.zeros((2, 2)), 0.0)
    with pytest.raises(ValueError, match="origin"):
        save_map(tmp_path / "x", np.zeros((2, 2)), 0.02, (0, 0, 1.0))
    with pytest.raises(ValueError, match="NaN"):
        save_map(tmp_path / "x", np.full((2, 2), np.nan), 0.02, mode="scale")


def test_tum_round_trip_and_quaternion_convention(tmp_path):
    rng = np.random.default_rng(2)
    poses = np.column_stack([rng.normal(size=20), rng.normal(size=20),
                             rng.uniform(-math.pi, math.pi, 20)])
    t = np.arange(20) * 0.5
    write_tum(tmp_path / "t.txt", t, poses, header="test")
    t2, p2 = read_tum(tmp_path / "t.txt")
    assert np.allclose(t2, t) and np.allclose(p2[:, :2], poses[:, :2], atol=1e-9)
    assert np.allclose(np.angle(np.exp(1j * (p2[:, 2] - poses[:, 2]))), 0, atol=1e-9)
    # A 90-degree yaw is qz = qw = sqrt(1/2).
    line = (tmp_path / "t.txt").read_text().splitlines()
    assert line[0] == "# test"
    write_tum(tmp_path / "q.txt", [0.0], [[1.0, 2.0, math.pi / 2]])
    vals = [float(v) for v in (tmp_path / "q.txt").read_text().splitlines()[-1].split()]
    assert np.allclose(vals, [0, 1, 2, 0, 0, 0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-9)


def test_tum_errors(tmp_path):
    with pytest.raises(UserError, match="not found"):
        read_tum(tmp_path / "none.txt")
    (tmp_path / "b.txt").write_text("0 1 2 3\n")
    with pytest.raises(UserError, match="line 1: expected 8 numbers"):
        read_tum(tmp_path / "b.txt")
    (tmp_path / "q.txt").write_text("0 1 2 0 0 0 0 2\n")
    with pytest.raises(UserError, match="quaternion norm"):
        read_tum(tmp_path / "q.txt")
