"""torchconic cameras check: one drawing per camera, the other cameras where the calibration puts them."""
import os

import cv2
import numpy as np
import pytest
import torch

from torchconic.app.camera_check import check_cameras, draw_camera_check
from torchconic.app.camera_formats import scale_world
from torchconic.app.dataset import DataError
from torchconic.cameras import CameraFileError, Cameras

SIZE = (120, 160)  # (H, W)


def rig():
    """Four cameras on a circle: each sees the opposite one (10 degrees above its axis), not its neighbours."""
    return Cameras.around(distance=500.0, num_cameras=4, image_size=SIZE, elevation_deg=10.0, start_deg=30.0)


def projected(cams, view, point):
    x = cams.R[view] @ torch.as_tensor(point, dtype=torch.float64) + cams.t[view]
    u, v = (cams.K[view] @ x)[:2] / x[2]
    return float(u), float(v), float(x[2])


def saturated(pixel):
    """A drawn colour, not the grey canvas nor a darkened grey image (their channels are equal)."""
    return int(pixel.max()) - int(pixel.min()) > 100


def write_data(tmp_path, cams, images=None):
    data = tmp_path / "data"
    cams.save(data / "cameras.json")
    for name, frames in (images or {}).items():
        (data / name).mkdir()
        for frame, image in frames.items():
            cv2.imwrite(str(data / name / frame), image)
    return str(data)


def test_check_writes_one_image_per_camera_with_the_others_drawn(tmp_path):
    cams = rig()
    H, W = SIZE
    images = {"cam0": {"000000.png": np.full((H, W), 200, np.uint8), "000001.png": np.full((H, W), 10, np.uint8)}}
    paths = check_cameras(write_data(tmp_path, cams, images), str(tmp_path / "check"))
    assert paths == [str(tmp_path / "check" / f"{n}.png") for n in cams.names]
    for view, path in enumerate(paths):
        image = cv2.imread(path)
        assert image.shape == (H, W, 3)
        opposite = (view + 2) % 4
        u, v, depth = projected(cams, view, cams.centers()[opposite])
        assert depth > 0 and 0 <= u < W and 0 <= v < H
        assert saturated(image[round(v), round(u)]), (view, image[round(v), round(u)])
        # The world origin is the white dot at the image centre.
        assert (image[round((H - 1) / 2), round((W - 1) / 2)] > 230).all()
    # cam0's canvas is its first frame (200, darkened), not the second (10), nor grey.
    first = cv2.imread(paths[0])
    assert (first == int(200 * 0.6)).all(axis=-1).mean() > 0.5
    assert (cv2.imread(paths[1]) == 96).all(axis=-1).mean() > 0.5


def test_notes_for_cameras_behind_or_outside():
    # cam0 and cam1 look at the origin from -y, cam1 behind cam0; cam2 looks from +x.
    eye = [[0.0, -500.0, 0.0], [0.0, -800.0, 50.0], [600.0, 0.0, 0.0]]
    cams = Cameras.look_at(eye, [0.0, 0.0, 0.0], image_size=SIZE, names=["front", "back", "side"])
    image, notes = draw_camera_check(cams, 0)
    assert notes[0] == "back: behind the camera" and notes[1].startswith("side: outside the image")
    assert image.shape == (*SIZE, 3)
    # In the camera behind, the front camera is in view, in front of the origin.
    image, notes = draw_camera_check(cams, 1)
    u, v, depth = projected(cams, 1, eye[0])
    assert depth > 0 and saturated(image[round(v), round(u)])
    assert not any(n.startswith("front") for n in notes)


def test_a_rig_in_metres_gets_a_note():
    cams = rig()
    assert not any("not in mm" in n for n in draw_camera_check(cams, 0)[1])
    metres = scale_world(cams, 1e-3)
    image, notes = draw_camera_check(metres, 0)
    assert "cameras 0.5 from the origin (median): translations not in mm?" in notes


def test_a_camera_to_world_mix_up_moves_the_dots(tmp_path):
    """The check tells a wrong convention: with R, t inverted the opposite camera is not where it was drawn."""
    cams = rig()
    wrong = Cameras(cams.K, cams.R.transpose(1, 2), cams.centers(), SIZE)  # camera-to-world read as world-to-camera
    right_image, _ = draw_camera_check(cams, 0)
    wrong_image, _ = draw_camera_check(wrong, 0)
    u, v, _ = projected(cams, 0, cams.centers()[2])
    assert saturated(right_image[round(v), round(u)]) and not saturated(wrong_image[round(v), round(u)])


def test_distorted_cameras_and_video_canvas(tmp_path):
    cams = rig()
    cams = Cameras(cams.K, cams.R, cams.t, SIZE, cams.names, torch.tensor([[-0.2, 0.05, 0.0, 0.0, 0.0]] * 4),
                   frame_offsets=[0, 0, 2, 0])
    data = write_data(tmp_path, cams)
    os.mkdir(os.path.join(data, "cam2"))
    for path in (os.path.join(data, "cam1.avi"), os.path.join(data, "cam2", "video.avi")):
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10.0, SIZE[::-1])
        for level in (220, 30, 150):
            writer.write(np.full((*SIZE, 3), level, np.uint8))
        writer.release()
    paths = check_cameras(data, str(tmp_path / "out"))
    # cam1: the first frame (220, darkened: 132); cam2: frame 2 (150 -> 90), its frame_offset. Undistorted,
    # with a black border where the lens maps outside the frame.
    for view, level in ((1, 132), (2, 90)):
        image = cv2.imread(paths[view]).astype(int)
        assert (np.abs(image - level) <= 3).all(axis=-1).mean() > 0.4, view
        assert (image == 0).all(axis=-1).mean() > 0.01, view


def test_check_errors(tmp_path):
    with pytest.raises(DataError, match="no such data folder"):
        check_cameras(str(tmp_path / "nope"), str(tmp_path / "out"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(CameraFileError, match="cameras.json: no such file"):
        check_cameras(str(tmp_path / "empty"), str(tmp_path / "out"))
    data = write_data(tmp_path, rig(), {"cam2": {"0.png": np.zeros((10, 10), np.uint8)}})
    with pytest.raises(DataError, match=r"0.png: image is 10x10 but cameras.json gives camera 'cam2' 160x120"):
        check_cameras(data, str(tmp_path / "out"))
