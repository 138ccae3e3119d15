import json
import math

import cv2
import numpy as np
import pytest
import torch
from kornia.geometry.camera import PinholeCamera

from torchconic.cameras import CameraFileError, Cameras
from torchconic.check import ShapeError


def random_cameras(num=3, seed=0, dist=None):
    rng = np.random.default_rng(seed)
    rvec = rng.normal(size=(num, 3))
    tvec = rng.normal(size=(num, 3)) * 50 + [0.0, 0.0, 600.0]
    K = np.array([[[500.0 + 10 * i, 0.0, 160.0], [0.0, 510.0, 120.0], [0.0, 0.0, 1.0]] for i in range(num)])
    return Cameras.from_opencv(K, rvec, tvec, (240, 320), dist=dist), (K, rvec, tvec)


def write_file(tmp_path, data):
    path = tmp_path / "cameras.json"
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def good_file_data(num=2):
    cams, _ = random_cameras(num)
    return {"cameras": [{"name": n, "K": cams.K[i].tolist(), "R": cams.R[i].tolist(), "t": cams.t[i].tolist(),
                         "width": 320, "height": 240} for i, n in enumerate(cams.names)]}


# ---------------------------------------------------------------- construction
def test_defaults_and_properties():
    cams, _ = random_cameras(3)
    assert cams.names == ["cam0", "cam1", "cam2"]
    assert cams.image_size == (240, 320) and cams.height == 240 and cams.width == 320
    assert len(cams) == cams.num_cameras == 3
    assert cams.dtype == torch.float64 and cams.device == torch.device("cpu")
    assert cams.dist is None
    assert "num_cameras=3" in repr(cams)


@pytest.mark.parametrize("field, shape", [("K", (3, 3, 4)), ("R", (2, 3, 3)), ("t", (3, 4)), ("t", (3,))])
def test_bad_shapes_raise(field, shape):
    cams, _ = random_cameras(3)
    args = {"K": cams.K, "R": cams.R, "t": cams.t}
    args[field] = torch.zeros(shape, dtype=torch.float64)
    with pytest.raises(ShapeError, match=field):
        Cameras(image_size=(240, 320), **args)
    assert issubclass(ShapeError, ValueError)


def test_bad_values_raise():
    cams, _ = random_cameras(2)
    K_bad = cams.K.clone()
    K_bad[1, 2, 0] = 0.5
    with pytest.raises(ValueError, match=r"K\[1\]"):
        Cameras(K_bad, cams.R, cams.t, (240, 320))
    with pytest.raises(ValueError, match=r"R\[0\]: not a rotation"):
        Cameras(cams.K, cams.R * 1.01, cams.t, (240, 320))
    reflection = cams.R.clone()
    reflection[0, 0] *= -1
    with pytest.raises(ValueError, match="not a rotation"):
        Cameras(cams.K, reflection, cams.t, (240, 320))
    for size in [(0, 320), (240.0, 320), (240,), 240, (True, 320)]:
        with pytest.raises(ValueError, match="image_size"):
            Cameras(cams.K, cams.R, cams.t, size)
    for names in [["a"], ["a", "a"], ["a", 1]]:
        with pytest.raises(ValueError, match="names"):
            Cameras(cams.K, cams.R, cams.t, (240, 320), names=names)
    with pytest.raises(ValueError, match="dist"):
        Cameras(cams.K, cams.R, cams.t, (240, 320), dist=torch.zeros(2, 6))


def test_array_likes_become_float64_and_tensors_keep_dtype():
    cams = Cameras([np.eye(3)], [np.eye(3).tolist()], [[0, 0, 1]], (2, 3))
    assert cams.K.dtype == cams.R.dtype == cams.t.dtype == torch.float64
    cams32 = Cameras(torch.eye(3)[None], torch.eye(3)[None], torch.ones(1, 3), (2, 3))
    assert cams32.dtype == torch.float32


def test_to_dtype_float32():
    cams, _ = random_cameras(3, dist=np.zeros((3, 5)))
    cams32 = cams.to(dtype=torch.float32)
    assert cams32 is not cams
    assert all(x.dtype == torch.float32 for x in (cams32.K, cams32.R, cams32.t, cams32.dist))
    assert cams32.names == cams.names and cams32.image_size == cams.image_size
    torch.testing.assert_close(cams32.K.double(), cams.K, rtol=1e-6, atol=0)
    same = cams.to()
    assert torch.equal(same.K, cams.K) and torch.equal(same.R, cams.R) and same.names == cams.names
    with pytest.raises(ValueError):
        cams.to(dtype=torch.int64)


def test_to_takes_a_dtype_alone_as_tensors_do():
    cams, _ = random_cameras(2, dist=np.zeros((2, 5)))
    cams32 = cams.to(torch.float32)
    assert all(x.dtype == torch.float32 for x in (cams32.K, cams32.R, cams32.t, cams32.dist))
    assert cams32.device == cams.device
    with pytest.raises(ValueError, match="two dtypes"):
        cams.to(torch.float32, torch.float64)
    with pytest.raises(ValueError, match="floating"):
        cams.to(torch.int64)


def test_indexing_keeps_2d_shapes():
    cams, _ = random_cameras(4, dist=np.arange(20.0).reshape(4, 5))
    one = cams[2]
    assert one.K.shape == (1, 3, 3) and one.t.shape == (1, 3) and one.names == ["cam2"]
    assert torch.equal(one.R[0], cams.R[2]) and torch.equal(one.dist[0], cams.dist[2])
    assert cams[-1].names == ["cam3"]
    assert cams[1:3].names == ["cam1", "cam2"]
    assert cams[[3, 0]].names == ["cam3", "cam0"]
    picked = cams[torch.tensor([0, 2])]
    assert picked.names == ["cam0", "cam2"] and torch.equal(picked.t, cams.t[[0, 2]])
    with pytest.raises(ValueError, match="names"):
        cams[[1, 1]]  # would repeat a name
    with pytest.raises(IndexError):
        cams[7]


# ---------------------------------------------------------------- geometry
def test_projection_matrices_consistent_with_project_points():
    cams, _ = random_cameras(3)
    points = torch.randn(5, 3, dtype=torch.float64) * 100
    P = cams.projection_matrices()
    assert P.shape == (3, 3, 4)
    hom = torch.einsum("cij,nj->nci", P, torch.cat([points, torch.ones(5, 1, dtype=torch.float64)], dim=1))
    torch.testing.assert_close(cams.project_points(points), hom[..., :2] / hom[..., 2:])


def test_project_points_batched_shapes():
    cams, _ = random_cameras(3)
    points = torch.randn(2, 4, 3, dtype=torch.float64)
    uv = cams.project_points(points)
    assert uv.shape == (2, 4, 3, 2)
    torch.testing.assert_close(uv[1, 2], cams.project_points(points[1, 2]))
    with pytest.raises(ShapeError):
        cams.project_points(torch.zeros(4, 2, dtype=torch.float64))


def test_centers_are_minus_rt_t():
    cams, _ = random_cameras(3)
    centers = cams.centers()
    # The centre is the point with camera coordinates zero.
    in_camera = torch.einsum("cij,cj->ci", cams.R, centers) + cams.t
    torch.testing.assert_close(in_camera, torch.zeros(3, 3, dtype=torch.float64))


def test_project_points_gradcheck():
    cams, _ = random_cameras(2)
    points = (torch.randn(4, 3, dtype=torch.float64) * 50).requires_grad_()
    assert torch.autograd.gradcheck(cams.project_points, (points,))


def test_project_points_differentiable_in_parameters():
    cams, _ = random_cameras(2)
    points = torch.randn(4, 3, dtype=torch.float64) * 50

    def project(K_top, t):  # the last row of K is fixed to [0, 0, 1]
        K = torch.cat([K_top, cams.K[:, 2:]], dim=1)
        return Cameras(K, cams.R, t, cams.image_size).project_points(points)

    K_top, t = cams.K[:, :2].clone().requires_grad_(), cams.t.clone().requires_grad_()
    assert torch.autograd.gradcheck(project, (K_top, t))


# ---------------------------------------------------------------- kornia and OpenCV
def test_kornia_round_trip_and_projection():
    cams, _ = random_cameras(3)
    pinhole = cams.to_kornia()
    assert isinstance(pinhole, PinholeCamera)
    assert pinhole.intrinsics.shape == pinhole.extrinsics.shape == (3, 4, 4)
    assert pinhole.height.tolist() == [240.0] * 3 and pinhole.width.tolist() == [320.0] * 3
    back = Cameras.from_kornia(pinhole, names=["a", "b", "c"])
    assert back.names == ["a", "b", "c"] and back.image_size == cams.image_size
    for a, b in [(back.K, cams.K), (back.R, cams.R), (back.t, cams.t)]:
        assert torch.equal(a, b)
    points = torch.randn(5, 3, dtype=torch.float64) * 100
    expected = pinhole.project(points.expand(3, 5, 3))  # camera b projects points[b]
    torch.testing.assert_close(cams.project_points(points), expected.transpose(0, 1))


def test_from_kornia_rejects_mixed_sizes():
    pinhole = random_cameras(2)[0].to_kornia()
    pinhole.width[1] = 640.0
    with pytest.raises(ValueError, match="one integer image size"):
        Cameras.from_kornia(pinhole)


def test_from_opencv_matches_rodrigues_and_project_points():
    cams, (K, rvec, tvec) = random_cameras(4, seed=1)
    points = np.random.default_rng(2).normal(size=(6, 3)) * 100
    uv = cams.project_points(torch.from_numpy(points))
    for i in range(4):
        np.testing.assert_allclose(cams.R[i].numpy(), cv2.Rodrigues(rvec[i])[0], atol=1e-12)
        expected, _ = cv2.projectPoints(points, rvec[i], tvec[i], K[i], np.zeros(5))
        np.testing.assert_allclose(uv[:, i].numpy(), expected[:, 0], rtol=1e-10, atol=1e-9)


def test_from_opencv_accepts_solvepnp_shapes():
    _, (K, rvec, tvec) = random_cameras(1)
    single = Cameras.from_opencv(K[0], rvec[0].reshape(3, 1), tvec[0].reshape(3, 1), (240, 320),
                                 dist=np.zeros((1, 5)))
    column = Cameras.from_opencv(torch.from_numpy(K[0]), rvec.reshape(1, 3, 1).tolist(), tvec.reshape(1, 3, 1),
                                 (240, 320))
    flat = Cameras.from_opencv(K[0].tolist(), rvec[0], tvec[0], (240, 320), names=["pnp"])
    for cams in (single, column, flat):
        assert cams.K.shape == (1, 3, 3) and cams.t.shape == (1, 3)
        torch.testing.assert_close(cams.R, single.R)
        torch.testing.assert_close(cams.t, single.t)
    assert single.dist.shape == (1, 5) and flat.names == ["pnp"]
    shared = Cameras.from_opencv(K[0], np.zeros((3, 3)), np.ones((3, 3)), (240, 320), dist=np.zeros(4))
    assert shared.K.shape == (3, 3, 3) and shared.dist.shape == (3, 4)
    with pytest.raises(ShapeError):
        Cameras.from_opencv(K[0], np.zeros((2, 4)), np.zeros((2, 3)), (240, 320))


# ---------------------------------------------------------------- look_at and around
def test_look_at_geometry():
    eye = torch.tensor([[400.0, -300.0, 200.0], [0.0, 0.0, 800.0], [-50.0, 600.0, -100.0]], dtype=torch.float64)
    target = torch.tensor([10.0, 20.0, 30.0], dtype=torch.float64)
    up = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    cams = Cameras.look_at(eye, target, up, image_size=(240, 320))
    torch.testing.assert_close(cams.centers(), eye)
    torch.testing.assert_close(cams.R @ cams.R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3))
    torch.testing.assert_close(torch.linalg.det(cams.R), torch.ones(3, dtype=torch.float64))
    principal = torch.tensor([159.5, 119.5], dtype=torch.float64)
    torch.testing.assert_close(cams.project_points(target), principal.expand(3, 2))
    above = cams.project_points(target + 10 * up)  # (C, C, 2): point of camera c seen by camera c
    for c in range(3):
        assert above[c, c, 1] < principal[1] - 1.0  # up is upward in the image (smaller v)
        torch.testing.assert_close(above[c, c, 0], principal[0])  # and straight up


def test_look_at_focal_length_is_horizontal_fov():
    cams = Cameras.look_at([[0.0, -500.0, 0.0]], [0.0, 0.0, 0.0], image_size=(240, 320), fov_deg=60.0)
    torch.testing.assert_close(cams.K[0, 0, 0], torch.tensor(160.0 / math.tan(math.radians(30.0)), dtype=torch.float64))
    assert cams.K[0, 0, 0] == cams.K[0, 1, 1]
    # A point on the edge of the field of view lands on the right edge of the image (u = W - 0.5).
    edge = torch.tensor([500.0 * math.tan(math.radians(30.0)), 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(cams.project_points(edge)[0], torch.tensor([319.5, 119.5], dtype=torch.float64))


def test_look_at_degenerate_raises():
    with pytest.raises(ValueError, match="equals its target"):
        Cameras.look_at([[1.0, 2.0, 3.0]], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="parallel"):
        Cameras.look_at([[0.0, 0.0, 500.0]], [0.0, 0.0, 0.0], up=(0.0, 0.0, 1.0))
    with pytest.raises(ShapeError):
        Cameras.look_at([[0.0, 0.0, 500.0]], [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])


def test_around():
    target = torch.tensor([10.0, -20.0, 30.0], dtype=torch.float64)
    cams = Cameras.around(target, distance=400.0, num_cameras=5, elevation_deg=30.0, start_deg=10.0)
    assert len(cams) == 5 and cams.names == [f"cam{i}" for i in range(5)]
    offsets = cams.centers() - target
    torch.testing.assert_close(offsets.norm(dim=-1), torch.full((5,), 400.0, dtype=torch.float64))
    torch.testing.assert_close(offsets[:, 2], torch.full((5,), 200.0, dtype=torch.float64))  # 400 sin 30
    azimuth = torch.rad2deg(torch.atan2(offsets[:, 1], offsets[:, 0]))
    torch.testing.assert_close(azimuth, torch.tensor([10.0, 82.0, 154.0, -134.0, -62.0], dtype=torch.float64))
    principal = torch.tensor([159.5, 119.5], dtype=torch.float64)
    torch.testing.assert_close(cams.project_points(target), principal.expand(5, 2))


# ---------------------------------------------------------------- JSON files
def test_save_load_round_trip_is_exact(tmp_path):
    cams, _ = random_cameras(3, dist=np.random.default_rng(3).normal(size=(3, 8)))
    cams.names = ["left", "right", "top"]
    path = tmp_path / "sub" / "dir" / "cameras.json"
    cams.save(path)
    loaded = Cameras.load(path)
    assert loaded.names == cams.names and loaded.image_size == cams.image_size
    for a, b in [(loaded.K, cams.K), (loaded.R, cams.R), (loaded.t, cams.t), (loaded.dist, cams.dist)]:
        assert a.dtype == torch.float64 and torch.equal(a, b)
    first = json.loads(path.read_text())["cameras"][0]
    assert set(first) == {"name", "K", "R", "t", "width", "height", "dist"}
    assert first["width"] == 320 and first["height"] == 240 and len(first["dist"]) == 8


def test_save_without_dist_writes_no_dist(tmp_path):
    cams, _ = random_cameras(2)
    cams.save(tmp_path / "c.json")
    assert all("dist" not in c for c in json.loads((tmp_path / "c.json").read_text())["cameras"])
    assert Cameras.load(tmp_path / "c.json").dist is None


def test_load_pads_mixed_dist_lengths(tmp_path):
    data = good_file_data(2)
    data["cameras"][0]["dist"] = [0.1, 0.2, 0.0, 0.0]
    data["cameras"][1]["dist"] = [0.1, 0.2, 0.0, 0.0, 0.3]
    cams = Cameras.load(write_file(tmp_path, data))
    assert cams.dist.tolist() == [[0.1, 0.2, 0.0, 0.0, 0.0], [0.1, 0.2, 0.0, 0.0, 0.3]]


def _edit(path, value):
    """Return a copy of a good file's data with ``data[path...] = value`` (``...`` deletes the key)."""
    data = good_file_data(2)
    *parents, key = path
    node = data
    for p in parents:
        node = node[p]
    if value is ...:
        del node[key]
    else:
        node[key] = value
    return data


LOAD_ERRORS = {
    "invalid json": ("{not json", "invalid JSON"),
    "no cameras key": ({"cams": []}, '"cameras" list'),
    "cameras not a list": ({"cameras": {}}, '"cameras" list'),
    "empty cameras": ({"cameras": []}, '"cameras" list'),
    "camera not an object": ({"cameras": [1]}, r"cameras\[0\]: expected an object"),
    "missing K": (_edit(("cameras", 1, "K"), ...), r"cameras\[1\]\.K: missing"),
    "missing name": (_edit(("cameras", 0, "name"), ...), r"cameras\[0\]\.name: missing"),
    "missing width": (_edit(("cameras", 0, "width"), ...), r"cameras\[0\]\.width: missing"),
    "R wrong shape": (_edit(("cameras", 0, "R"), [[1.0, 0.0], [0.0, 1.0]]), r"cameras\[0\]\.R: expected 3x3 numbers"),
    "R strings": (_edit(("cameras", 0, "R"), [["1", 0, 0], [0, 1, 0], [0, 0, 1]]), r"cameras\[0\]\.R: expected 3x3"),
    "t wrong length": (_edit(("cameras", 1, "t"), [1.0, 2.0]), r"cameras\[1\]\.t: expected 3 numbers"),
    "t boolean": (_edit(("cameras", 1, "t"), [True, 2.0, 3.0]), r"cameras\[1\]\.t: expected 3"),
    "K bad last row": (_edit(("cameras", 0, "K"), [[500, 0, 1], [0, 500, 1], [0, 1, 1]]), r"cameras\[0\]\.K: last row"),
    "name not a string": (_edit(("cameras", 0, "name"), 3), r"cameras\[0\]\.name: expected a string"),
    "zero width": (_edit(("cameras", 0, "width"), 0), r"cameras\[0\]\.width: expected a positive integer"),
    "negative height": (_edit(("cameras", 1, "height"), -5), r"cameras\[1\]\.height: expected a positive integer"),
    "float width": (_edit(("cameras", 0, "width"), 320.5), r"cameras\[0\]\.width: expected a positive integer"),
    "different width": (_edit(("cameras", 1, "width"), 640), r"cameras\[1\]\.width: 640 differs"),
    "different height": (_edit(("cameras", 1, "height"), 480), r"cameras\[1\]\.height: 480 differs"),
    "duplicate name": (_edit(("cameras", 1, "name"), "cam0"), r"cameras\[1\]\.name: duplicate name 'cam0'"),
    "R not rotation": (_edit(("cameras", 1, "R"), [[2.0, 0, 0], [0, 1, 0], [0, 0, 1]]), r"cameras\[1\]\.R: not a rot"),
    "R reflection": (_edit(("cameras", 0, "R"), [[-1.0, 0, 0], [0, 1, 0], [0, 0, 1]]), r"cameras\[0\]\.R: not a rot"),
    "t NaN": (_edit(("cameras", 0, "t"), [float("nan"), 0.0, 0.0]), r"cameras\[0\]\.t: expected 3 numbers"),
    "t huge int": (_edit(("cameras", 0, "t"), [10**400, 0, 0]), r"cameras\[0\]\.t: expected 3 numbers"),
    "bad dist length": (_edit(("cameras", 0, "dist"), [0.0] * 6), r"cameras\[0\]\.dist: expected a list"),
    "dist on some cameras": (_edit(("cameras", 1, "dist"), [0.0] * 5), r"cameras\[1\]\.dist: give dist for all"),
}


@pytest.mark.parametrize("case", list(LOAD_ERRORS))
def test_load_errors_are_one_line_and_name_the_field(tmp_path, case):
    content, pattern = LOAD_ERRORS[case]
    path = write_file(tmp_path, content)
    with pytest.raises(CameraFileError, match=pattern) as info:
        Cameras.load(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path))


def test_load_missing_file(tmp_path):
    path = tmp_path / "nope.json"
    with pytest.raises(CameraFileError, match="nope.json: no such file") as info:
        Cameras.load(path)
    assert "\n" not in str(info.value)
    assert issubclass(CameraFileError, ValueError)


def test_downsampled_cameras_project_to_coarse_pixels():
    cams = Cameras.around(num_cameras=2, image_size=(120, 160)).to(dtype=torch.float64)
    coarse = cams.downsampled(2)
    assert coarse.image_size == (60, 80)
    pts = torch.randn(7, 3, dtype=torch.float64) * 30
    fine_uv, coarse_uv = cams.project_points(pts), coarse.project_points(pts)
    assert torch.allclose(coarse_uv, (fine_uv + 0.5) / 2 - 0.5, atol=1e-9)
    with pytest.raises(ValueError, match="divisible"):
        cams.downsampled(7)


def test_upsampled_cameras_keep_pixel_centres():
    cams = Cameras.around(num_cameras=2, image_size=(30, 40)).to(dtype=torch.float64)
    big = cams.upsampled(3)
    assert big.image_size == (90, 120)
    point = torch.tensor([5.0, 30.0, -4.0], dtype=torch.float64)
    assert torch.allclose(big.project_points(point), 3 * cams.project_points(point) + 1, atol=1e-9)
    assert torch.allclose(big.downsampled(3).K, cams.K, atol=1e-12)


# ---------------------------------------------------------------- frame offsets
def test_frame_offsets_default_to_zero_and_follow_subsets():
    cams, _ = random_cameras(3)
    assert cams.frame_offsets == [0, 0, 0]
    cams = Cameras(cams.K, cams.R, cams.t, (240, 320), frame_offsets=[0, 5, 12])
    assert cams.frame_offsets == [0, 5, 12]
    assert cams[1].frame_offsets == [5] and cams[[2, 0]].frame_offsets == [12, 0]
    assert cams.to(dtype=torch.float32).frame_offsets == [0, 5, 12]
    assert cams.downsampled(2).frame_offsets == [0, 5, 12] and cams.upsampled(2).frame_offsets == [0, 5, 12]
    assert Cameras(cams.K, cams.R, cams.t, (240, 320), frame_offsets=np.array([1, 2, 3])).frame_offsets == [1, 2, 3]


@pytest.mark.parametrize("offsets", [[0, 1], [0, -1, 2], [0, 1.0, 2], [0, True, 2], 3, ["1", 0, 0]])
def test_bad_frame_offsets_raise(offsets):
    cams, _ = random_cameras(3)
    with pytest.raises(ValueError, match="frame_offsets: expected 3 non-negative integers"):
        Cameras(cams.K, cams.R, cams.t, (240, 320), frame_offsets=offsets)


def test_frame_offsets_save_and_load(tmp_path):
    cams, _ = random_cameras(3)
    cams = Cameras(cams.K, cams.R, cams.t, (240, 320), frame_offsets=[0, 5, 12])
    cams.save(tmp_path / "c.json")
    assert [c["frame_offset"] for c in json.loads((tmp_path / "c.json").read_text())["cameras"]] == [0, 5, 12]
    assert Cameras.load(tmp_path / "c.json").frame_offsets == [0, 5, 12]
    # Files without offsets load as all zero; a camera without one is at 0.
    data = good_file_data(3)
    data["cameras"][2]["frame_offset"] = 7
    assert Cameras.load(write_file(tmp_path, data)).frame_offsets == [0, 0, 7]


@pytest.mark.parametrize("value", [-1, 2.0, True, "3", None])
def test_load_rejects_bad_frame_offset(tmp_path, value):
    path = write_file(tmp_path, _edit(("cameras", 1, "frame_offset"), value))
    with pytest.raises(CameraFileError, match=r"cameras\[1\]\.frame_offset: expected a non-negative integer") as info:
        Cameras.load(path)
    assert "\n" not in str(info.value) and str(info.value).startswith(str(path))
