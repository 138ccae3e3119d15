"""Calibration readers: files written by hand in each format from known cameras read back to the same cameras."""
import math

import cv2
import numpy as np
import pytest
import torch

from torchconic.app.camera_formats import (FORMATS, CalibrationFileError, import_cameras, read_anipose, read_colmap,
                                           read_easymocap, read_opencv, scale_world)
from torchconic.cameras import Cameras
from torchconic.errors import InputFileError, TorchconicError

SIZE = (240, 320)  # (H, W)


def known_cameras(dist_length=5, names=("left", "right", "top")):
    """Three cameras around the origin, fx != fy and an off-centre principal point (catches swaps), distorted."""
    base = Cameras.around(distance=800.0, num_cameras=3, image_size=SIZE, elevation_deg=25.0, start_deg=15.0)
    K = base.K.clone()
    K[:, 0, 0] += torch.tensor([0.0, 7.0, -11.0], dtype=torch.float64)
    K[:, 0, 2] += torch.tensor([3.25, -4.5, 1.0], dtype=torch.float64)
    K[:, 1, 2] += torch.tensor([-2.0, 5.75, 0.5], dtype=torch.float64)
    dist = torch.tensor([[-0.21, 0.043, 0.0011, -0.0023, 0.012], [0.1, -0.02, 0.0, 0.0005, 0.0],
                         [0.05, 0.0, -0.001, 0.0, -0.003]], dtype=torch.float64)[:, :dist_length]
    return Cameras(K, base.R, base.t, SIZE, list(names), dist)


def points():
    return np.random.default_rng(0).normal(size=(20, 3)) * 80.0


def assert_same_cameras(read, expected, tol=1e-9, X=None):
    """Same names, size and projections (pinhole and with OpenCV's distortion) of ``X`` (default
    :func:`points`, about the origin) within ``tol`` pixels."""
    assert read.names == expected.names and read.image_size == expected.image_size
    assert read.dtype == torch.float64
    X = points() if X is None else X
    np.testing.assert_allclose(read.project_points(torch.from_numpy(X)).numpy(),
                               expected.project_points(torch.from_numpy(X)).numpy(), rtol=0, atol=tol)
    for c in range(len(expected)):
        def distorted(cams):
            rvec = cv2.Rodrigues(cams.R[c].numpy())[0]
            dist = np.zeros(5) if cams.dist is None else cams.dist[c].numpy()
            return cv2.projectPoints(X, rvec, cams.t[c].numpy(), cams.K[c].numpy(), dist)[0][:, 0]
        np.testing.assert_allclose(distorted(read), distorted(expected), rtol=0, atol=tol)


def matrix_yaml(key, matrix):
    """An EasyMocap-style ``!!opencv-matrix`` entry, with every digit of each float."""
    matrix = np.asarray(matrix, dtype=np.float64).reshape(len(matrix), -1)
    data = ", ".join(repr(float(v)) for v in matrix.reshape(-1))
    return f"{key}: !!opencv-matrix\n  rows: {matrix.shape[0]}\n  cols: {matrix.shape[1]}\n  dt: d\n  data: [{data}]\n"


def toml_list(values):
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        return "[ " + ", ".join(repr(float(v)) for v in values) + "]"
    return "[ " + ", ".join(toml_list(row) for row in values) + "]"


def rotation_to_quaternion(R):
    """(w, x, y, z) of a rotation matrix, Shepperd's method (independent of the reader's conversion)."""
    trace = np.trace(R)
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        return np.array([s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
    q = np.zeros(4)
    q[0] = (R[k, j] - R[j, k]) / s
    q[1 + i] = s / 4
    q[1 + j] = (R[j, i] + R[i, j]) / s
    q[1 + k] = (R[k, i] + R[i, k]) / s
    return q


# ---------------------------------------------------------------- opencv
def write_opencv(path, cams, c, rotation="R"):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", cams.width)
    fs.write("image_height", cams.height)
    fs.write("camera_matrix", cams.K[c].numpy())
    fs.write("distortion_coefficients", cams.dist[c].numpy().reshape(1, -1))
    if rotation == "R":
        fs.write("R", cams.R[c].numpy())
        fs.write("T", cams.t[c].numpy().reshape(3, 1))
    else:  # Rodrigues vectors under R, or as rvec / tvec
        fs.write(rotation, cv2.Rodrigues(cams.R[c].numpy())[0])
        fs.write("tvec" if rotation == "rvec" else "T", cams.t[c].numpy().reshape(3, 1))
    fs.release()
    return str(path)


@pytest.mark.parametrize("ext", ["yml", "xml"])
def test_opencv_round_trip(tmp_path, ext):
    cams = known_cameras()
    paths = [write_opencv(tmp_path / f"{name}.{ext}", cams, c, rotation)
             for c, (name, rotation) in enumerate(zip(cams.names, ["R", "rvec", "R_rodrigues"]))]
    # The third file stores a Rodrigues vector under "R" (written as such by some scripts).
    text = open(paths[2]).read().replace("R_rodrigues", "R")
    open(paths[2], "w").write(text)
    read = read_opencv(paths)
    assert_same_cameras(read, cams)
    assert torch.allclose(read.dist, cams.dist, rtol=0, atol=1e-15)
    assert_same_cameras(import_cameras("opencv", paths), cams)


def test_opencv_plain_lists_and_given_size(tmp_path):
    cams = known_cameras()[0]
    K, R, t, d = (x[0].tolist() for x in (cams.K, cams.R, cams.t, cams.dist))
    path = tmp_path / "left.yaml"
    path.write_text("%YAML:1.0\n---\n" f"camera_matrix: {K}\ndistortion_coefficients: {d}\nR: {R}\nT: {t}\n")
    with pytest.raises(CalibrationFileError, match="no image size"):
        read_opencv([str(path)])
    assert_same_cameras(read_opencv([str(path)], image_size=SIZE), cams)


def test_opencv_rounded_rotation_is_reorthonormalised(tmp_path, caplog):
    cams = known_cameras()[0]
    path = write_opencv(tmp_path / "left.yml", cams, 0)
    text = open(path).read()
    rounded = np.round(cams.R[0].numpy(), 5)
    start = text.index("R: !!opencv-matrix")
    end = text.index("T: !!opencv-matrix")
    open(path, "w").write(text[:start] + matrix_yaml("R", rounded) + text[end:])
    read = read_opencv([path])
    assert "nearest rotation" in caplog.text
    R = read.R[0].numpy()
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R, cams.R[0].numpy(), atol=2e-5)  # within the rounding


def test_opencv_stereo_calib_pair(tmp_path):
    """stereo_calib.cpp's intrinsics.yml (M1 D1 M2 D2) and extrinsics.yml (R T: camera 1 to camera 2)."""
    cams = known_cameras()[:2]
    # Camera 1 is the world: X1 = R1 X + t1, so x2 = R2 R1^T (X1 - t1) + t2 = R X1 + T.
    R = cams.R[1] @ cams.R[0].T
    T = cams.t[1] - R @ cams.t[0]
    intrinsics = cv2.FileStorage(str(tmp_path / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for i in (0, 1):
        intrinsics.write(f"M{i + 1}", cams.K[i].numpy())
        intrinsics.write(f"D{i + 1}", cams.dist[i].numpy()[None])
    intrinsics.release()
    extrinsics = cv2.FileStorage(str(tmp_path / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    extrinsics.write("R", R.numpy())
    extrinsics.write("T", T.numpy()[:, None])
    extrinsics.write("R1", np.eye(3))  # the rectification, ignored
    extrinsics.release()
    read = read_opencv([str(tmp_path / "intrinsics.yml"), str(tmp_path / "extrinsics.yml")], image_size=SIZE)
    # The same rig in camera 1's frame: world points move with it, projections do not change.
    in_cam1 = Cameras(cams.K, cams.R @ cams.R[0].T, cams.t - (cams.R @ cams.R[0].T @ cams.t[0]), SIZE,
                      ["cam1", "cam2"], cams.dist)
    assert_same_cameras(read, in_cam1, X=points() @ cams.R[0].numpy().T + cams.t[0].numpy())
    with pytest.raises(CalibrationFileError, match=r"intrinsics.yml: R: missing \(stereo calibration"):
        read_opencv([str(tmp_path / "intrinsics.yml")], image_size=SIZE)


# ---------------------------------------------------------------- easymocap
def write_easymocap(folder, cams, rotation_keys=("R", "Rot")):
    """intri.yml and extri.yml as EasyMocap's FileStorage writes them (but every digit kept)."""
    head = "%YAML:1.0\r\n---\r\n"
    names = "names:\r\n" + "".join(f'  - "{n}"\r\n' for n in cams.names)
    intri, extri = head + names, head + names
    for c, n in enumerate(cams.names):
        intri += matrix_yaml(f"K_{n}", cams.K[c].numpy()) + matrix_yaml(f"dist_{n}", cams.dist[c].numpy()[None])
        if "R" in rotation_keys:
            extri += matrix_yaml(f"R_{n}", cv2.Rodrigues(cams.R[c].numpy())[0])
        if "Rot" in rotation_keys:
            extri += matrix_yaml(f"Rot_{n}", cams.R[c].numpy())
        extri += matrix_yaml(f"T_{n}", cams.t[c].numpy()[:, None])
    folder.mkdir(exist_ok=True)
    (folder / "intri.yml").write_text(intri)
    (folder / "extri.yml").write_text(extri)
    return [str(folder / "intri.yml"), str(folder / "extri.yml")]


@pytest.mark.parametrize("rotation_keys", [("R", "Rot"), ("Rot",), ("R",)])
def test_easymocap_round_trip(tmp_path, rotation_keys):
    cams = known_cameras(names=("01", "02", "03"))
    paths = write_easymocap(tmp_path / "calib", cams, rotation_keys)
    assert_same_cameras(read_easymocap(paths, image_size=SIZE), cams)
    assert_same_cameras(read_easymocap(paths[::-1], image_size=SIZE), cams)  # order does not matter
    assert_same_cameras(import_cameras("easymocap", [str(tmp_path / "calib")], SIZE), cams)  # the folder


def test_easymocap_needs_an_image_size(tmp_path):
    paths = write_easymocap(tmp_path, known_cameras())
    with pytest.raises(CalibrationFileError, match=r"intri.yml: camera 'left': the file gives no image size"):
        read_easymocap(paths)


def test_easymocap_metres_scaled_to_mm(tmp_path):
    cams = known_cameras()
    metres = scale_world(cams, 1e-3)
    read = scale_world(read_easymocap(write_easymocap(tmp_path, metres), image_size=SIZE), 1000.0)
    assert_same_cameras(read, cams)


# ---------------------------------------------------------------- anipose / Pose2Sim
def write_anipose(path, cams, pose2sim=False):
    text = ""
    for c, name in enumerate(cams.names):
        size = [float(cams.width), float(cams.height)] if pose2sim else [cams.width, cams.height]
        dist = cams.dist[c].numpy()
        text += (f"[cam_{c}]\nname = \"{name}\"\nsize = [ {size[0]}, {size[1]},]\n"
                 f"matrix = {toml_list(cams.K[c].numpy())}\ndistortions = {toml_list(dist)}\n"
                 f"rotation = {toml_list(cv2.Rodrigues(cams.R[c].numpy())[0][:, 0])}\n"
                 f"translation = {toml_list(cams.t[c].numpy())}\n")
        text += "fisheye = false\n\n" if pose2sim else "\n"
    text += "[metadata]\nadjusted = false\nerror = 0.0\n"
    path.write_text(text)
    return [str(path)]


def test_anipose_round_trip(tmp_path):
    cams = known_cameras()
    paths = write_anipose(tmp_path / "calibration.toml", cams)
    assert_same_cameras(read_anipose(paths), cams)
    assert_same_cameras(import_cameras("anipose", paths, SIZE), cams)  # a given size that agrees


def test_pose2sim_round_trip_in_metres(tmp_path):
    cams = known_cameras(dist_length=4)
    paths = write_anipose(tmp_path / "Calib.toml", scale_world(cams, 1e-3), pose2sim=True)
    assert_same_cameras(scale_world(read_anipose(paths), 1000.0), cams)


# ---------------------------------------------------------------- colmap
def write_colmap(folder, cams, models=("OPENCV", "PINHOLE", "SIMPLE_RADIAL")):
    """cameras.txt / images.txt for ``cams`` (whose dist each ``models`` entry can hold)."""
    lines, images = ["# Camera list with one line of data per camera:"], ["# Image list with two lines per image:"]
    for c, (name, model) in enumerate(zip(cams.names, models)):
        K, d = cams.K[c].numpy(), cams.dist[c].numpy()
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5  # COLMAP's pixel centre is at 0.5
        params = {"PINHOLE": [fx, fy, cx, cy], "SIMPLE_PINHOLE": [fx, cx, cy], "SIMPLE_RADIAL": [fx, cx, cy, d[0]],
                  "RADIAL": [fx, cx, cy, d[0], d[1]], "OPENCV": [fx, fy, cx, cy, *d[:4]]}[model]
        lines.append(f"{c + 1} {model} {cams.width} {cams.height} " + " ".join(repr(float(p)) for p in params))
        q, t = rotation_to_quaternion(cams.R[c].numpy()), cams.t[c].numpy()
        if c == 1:
            q = -q  # the same rotation
        image = f"{name}/000000.png" if c % 2 == 0 else f"{name}.jpg"
        images.append(f"{c + 7} " + " ".join(repr(float(v)) for v in [*q, *t]) + f" {c + 1} {image}")
        images.append("" if c == 0 else "12.5 30.25 -1 100.0 20.0 4")  # POINTS2D, empty for the first image
    folder.mkdir(exist_ok=True)
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    (folder / "images.txt").write_text("\n".join(images) + "\n")
    return [str(folder / "cameras.txt"), str(folder / "images.txt")]


def test_colmap_round_trip(tmp_path):
    cams = known_cameras(dist_length=4)
    K = cams.K.clone()
    K[2, 1, 1] = K[2, 0, 0]  # SIMPLE_RADIAL has one focal length
    expected = Cameras(K, cams.R, cams.t, SIZE, cams.names,
                       cams.dist * torch.tensor([[1.0] * 4, [0.0] * 4, [1.0, 0, 0, 0]], dtype=torch.float64))
    paths = write_colmap(tmp_path / "sparse", expected)
    read = read_colmap(paths)
    assert_same_cameras(read, expected)
    assert_same_cameras(import_cameras("colmap", [str(tmp_path / "sparse")]), expected)
    assert read.dist[1].abs().max() == 0  # PINHOLE: no distortion


def test_colmap_conventions_by_hand(tmp_path):
    """A quarter turn about z and a principal point at the image centre, written as COLMAP would."""
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 320 240 500 510 160 120\n")
    s = math.sqrt(0.5)
    (tmp_path / "images.txt").write_text(f"1 {s} 0 0 {s} 10 20 30 1 cam0.png\n\n")
    cams = read_colmap([str(tmp_path / "cameras.txt"), str(tmp_path / "images.txt")])
    assert cams.names == ["cam0"] and cams.dist is None and cams.image_size == (240, 320)
    np.testing.assert_allclose(cams.R[0].numpy(), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    assert cams.t[0].tolist() == [10.0, 20.0, 30.0]
    assert cams.K[0].tolist() == [[500.0, 0.0, 159.5], [0.0, 510.0, 119.5], [0.0, 0.0, 1.0]]
    # A point on the optical axis lands on the image centre: (160, 120) in COLMAP's pixels, (159.5, 119.5) in ours.
    on_axis = cams.centers()[0] + 400.0 * cams.R[0, 2]
    assert torch.allclose(cams.project_points(on_axis)[0], torch.tensor([159.5, 119.5], dtype=torch.float64),
                          rtol=0, atol=1e-12)


# ---------------------------------------------------------------- errors
def _opencv_file(tmp_path, text, name="cam.yml"):
    path = tmp_path / name
    path.write_text(text)
    return [str(path)]


GOOD_K = "[[500, 0, 160], [0, 500, 120], [0, 0, 1]]"
POSE = "R: [0, 0, 0]\nT: [0, 0, 500]\n"

ERRORS = {
    "missing file": (lambda p: ("opencv", [str(p / "nope.yml")]), r"nope.yml: no such file"),
    "empty file": (lambda p: ("opencv", _opencv_file(p, "")), r"cam.yml: empty file"),
    "not parseable": (lambda p: ("opencv", _opencv_file(p, "%YAML:1.0\n---\nK: [1, 2\n")), r"cam.yml: cannot parse"),
    "no camera_matrix": (lambda p: ("opencv", _opencv_file(p, "%YAML:1.0\n---\n" + POSE)),
                         r"cam.yml: camera_matrix: missing"),
    "bad matrix": (lambda p: ("opencv", _opencv_file(p, f"camera_matrix: [[1, 2], [3, 4]]\n{POSE}")),
                   r"cam.yml: camera_matrix: expected a 3x3 matrix"),
    "bad last row": (lambda p: ("opencv", _opencv_file(p, f"camera_matrix: [[500, 0, 1], [0, 500, 1], [0, 1, 1]]\n"
                                                          f"{POSE}")), r"camera_matrix: not a camera matrix"),
    "strings": (lambda p: ("opencv", _opencv_file(p, f"camera_matrix: [[a, 0, 1], [0, 500, 1], [0, 0, 1]]\n"
                                                     f"{POSE}")), r"camera_matrix: expected numbers"),
    "intrinsics only": (lambda p: ("opencv", _opencv_file(p, f"camera_matrix: {GOOD_K}\n")),
                        r"cam.yml: no R \(or rvec\): the camera's pose"),
    "not a rotation": (lambda p: ("opencv", _opencv_file(p, f"camera_matrix: {GOOD_K}\nR: [[1, 0, 0], [0, 1, 0], "
                                                            "[0, 0, -1]]\nT: [0, 0, 1]\n")),
                       r"cam.yml: R: not a rotation matrix"),
    "bad dist": (lambda p: ("opencv", _opencv_file(p, f"camera_matrix: {GOOD_K}\ndistortion_coefficients: [1, 2, 3]\n"
                                                      f"{POSE}")), r"distortion_coefficients: expected 4, 5, 8"),
    "half a size": (lambda p: ("opencv", _opencv_file(p, f"camera_matrix: {GOOD_K}\nimage_width: 320\n{POSE}")),
                    r"cam.yml: image_height: expected a positive whole number"),
    "sizes differ": (lambda p: ("opencv", _opencv_file(p, f"camera_matrix: {GOOD_K}\nimage_width: 320\n"
                                                          f"image_height: 240\n{POSE}", "a.yml")
                                + _opencv_file(p, f"camera_matrix: {GOOD_K}\nimage_width: 640\nimage_height: 480\n"
                                                  f"{POSE}", "b.yml")),
                     r"b.yml: image size 640x480 differs from .*a.yml's 320x240"),
    "duplicate names": (lambda p: ("opencv", _opencv_file(p, f"camera_matrix: {GOOD_K}\n{POSE}", "a.yml")
                                   + _opencv_file(p, f"camera_matrix: {GOOD_K}\n{POSE}", "a.xml")),
                        r"a.xml: camera name 'a' already used by"),
    "easymocap missing T": (lambda p: ("easymocap", _opencv_file(p, f"names: [a]\nK_a: {GOOD_K}\n", "intri.yml")
                                       + _opencv_file(p, "names: [a]\nT_b: [0, 0, 1]\nR_a: [0, 0, 0]\n", "extri.yml")),
                            r"extri.yml: T_a: missing"),
    "easymocap no extri": (lambda p: ("easymocap", _opencv_file(p, f"names: [a]\nK_a: {GOOD_K}\n", "intri.yml")),
                           r"intri.yml: no extri.yml \(T_<name> keys\) among these files"),
    "anipose invalid toml": (lambda p: ("anipose", _opencv_file(p, "[cam_0\nname = 1\n", "calibration.toml")),
                             r"calibration.toml: invalid TOML"),
    "anipose fisheye": (lambda p: ("anipose", _opencv_file(p, "[cam_0]\nfisheye = true\n", "calibration.toml")),
                        r"calibration.toml: \[cam_0\]: fisheye cameras are not supported"),
    "anipose missing matrix": (lambda p: ("anipose", _opencv_file(p, "[cam_0]\nsize = [320, 240]\n", "c.toml")),
                               r"c.toml: \[cam_0\]\.matrix: missing"),
    "anipose matrix rotation": (lambda p: ("anipose", _opencv_file(
        p, f"[cam_0]\nsize = [320, 240]\nmatrix = {GOOD_K}\nrotation = {GOOD_K}\ntranslation = [0, 0, 1]\n", "c.toml")),
        r"\[cam_0\]\.rotation: expected a Rodrigues vector"),
    "anipose no cameras": (lambda p: ("anipose", _opencv_file(p, "[metadata]\nerror = 0\n", "c.toml")),
                           r"c.toml: no camera tables"),
    "colmap unsupported model": (lambda p: ("colmap", _opencv_file(p, "1 OPENCV_FISHEYE 320 240 1 1 1 1 0 0 0 0\n",
                                                                  "cameras.txt")
                                            + _opencv_file(p, "", "images.txt")),
                                 r"cameras.txt: line 1: unsupported camera model OPENCV_FISHEYE"),
    "colmap parameter count": (lambda p: ("colmap", _opencv_file(p, "# c\n1 PINHOLE 320 240 500 160 120\n",
                                                                "cameras.txt") + _opencv_file(p, "", "images.txt")),
                               r"cameras.txt: line 2: PINHOLE has 4 parameters"),
    "colmap unknown camera": (lambda p: ("colmap", _opencv_file(p, "1 PINHOLE 320 240 500 500 160 120\n",
                                                               "cameras.txt")
                                         + _opencv_file(p, "1 1 0 0 0 0 0 5 2 a.png\n\n", "images.txt")),
                              r"images.txt: line 1: CAMERA_ID 2 is not in"),
    "colmap bad quaternion": (lambda p: ("colmap", _opencv_file(p, "1 PINHOLE 320 240 500 500 160 120\n",
                                                               "cameras.txt")
                                         + _opencv_file(p, "1 0 0 0 0 0 0 5 1 a.png\n\n", "images.txt")),
                              r"images.txt: line 1: QW QX QY QZ: not a rotation quaternion"),
    "colmap wrong files": (lambda p: ("colmap", _opencv_file(p, "", "a.txt")), r"expected COLMAP's cameras.txt"),
}


@pytest.mark.parametrize("case", list(ERRORS))
def test_errors_are_one_line_and_name_the_file(tmp_path, case):
    make, pattern = ERRORS[case]
    format, paths = make(tmp_path)
    with pytest.raises(CalibrationFileError, match=pattern) as info:
        import_cameras(format, paths)
    assert "\n" not in str(info.value) and str(tmp_path) in str(info.value)


def test_bad_arguments():
    assert FORMATS == ("opencv", "easymocap", "anipose", "colmap")
    assert issubclass(CalibrationFileError, InputFileError)
    with pytest.raises(TorchconicError, match="unknown calibration format 'vicon'"):
        import_cameras("vicon", ["a.xcp"])
    with pytest.raises(TorchconicError, match="no calibration file"):
        import_cameras("opencv", [])
    with pytest.raises(TorchconicError, match="positive number"):
        scale_world(known_cameras(), 0.0)
