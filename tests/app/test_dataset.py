import json
import logging
import os

import cv2
import numpy as np
import pytest
import torch

import torchconic as tc
from torchconic.app.dataset import DataError, Dataset, read_image, silhouette_from_image
from torchconic.cameras import demo_cameras
from torchconic.errors import InputFileError, TorchconicError

H, W = 30, 40


def _disc(value=255, centre=(20, 15), radius=6, shape=(H, W), background=0):
    image = np.full(shape, background, np.uint8)
    cv2.circle(image, centre, radius, value, -1)
    return image


def _folder(root, frames=("000000", "000001", "000002"), cameras=2, **save):
    cams = demo_cameras(cameras, (H, W))
    cams.save(os.path.join(root, "cameras.json"))
    for name in cams.names:
        os.makedirs(os.path.join(root, name))
        for frame in frames:
            cv2.imwrite(os.path.join(root, name, f"{frame}.png"), _disc())
    return str(root)


@pytest.fixture
def data(tmp_path):
    return _folder(tmp_path)


def test_open_lists_frames_in_natural_order_and_ignores_other_files(tmp_path):
    root = _folder(tmp_path, frames=("f2", "f10", "f1"))
    for name in ("cam0", "cam1"):
        open(os.path.join(root, name, "notes.txt"), "w").close()
    ds = Dataset.open(root)
    assert ds.frames == ["f1", "f2", "f10"] and len(ds) == 3
    assert ds.files[1][2] == os.path.join(root, "cam1", "f10.png")
    assert ds.cameras.names == ["cam0", "cam1"] and ds.synth == {}


def test_masks_are_detected_and_logged(data, caplog):
    ds = Dataset.open(data)
    with caplog.at_level(logging.INFO, logger="torchconic"):
        assert ds.choose_methods() == ["mask", "mask"]
    assert "silhouettes of cam0: binary masks" in caplog.text
    sil, empty = ds.silhouettes(1)
    assert sil.shape == (2, H, W) and sil.dtype == np.float32 and empty == []
    assert set(np.unique(sil)) == {0.0, 1.0} and sil[0].sum() == (_disc() > 0).sum()


def test_empty_silhouettes_are_reported(data):
    cv2.imwrite(os.path.join(data, "cam1", "000002.png"), np.zeros((H, W), np.uint8))
    ds = Dataset.open(data)
    assert ds.silhouettes(2)[1] == [1] and ds.silhouettes(0)[1] == []


def test_background_subtraction(data, caplog):
    rng = np.random.default_rng(0)
    scene = rng.integers(60, 200, (H, W, 3), dtype=np.uint8)
    os.makedirs(os.path.join(data, "background"))
    for cam in ("cam0", "cam1"):
        cv2.imwrite(os.path.join(data, "background", f"{cam}.png"), scene)
        image = scene.copy()
        cv2.circle(image, (20, 15), 6, (10, 240, 30), -1)
        cv2.imwrite(os.path.join(data, cam, "000000.png"), image)
        cv2.imwrite(os.path.join(data, cam, "000001.png"), scene)  # an empty scene stays empty
    ds = Dataset.open(data)
    with caplog.at_level(logging.INFO, logger="torchconic"):
        assert ds.choose_methods() == ["background", "background"]
    assert "background subtraction against" in caplog.text
    sil, empty = ds.silhouettes(0)
    truth = _disc() > 0
    assert (sil[0].astype(bool) != truth).sum() <= 4 and empty == []
    assert ds.silhouettes(1)[1] == [0, 1]


@pytest.mark.parametrize("hand,back", [(230, 20), (20, 230)])
def test_threshold_by_otsu_either_polarity(hand, back):
    rng = np.random.default_rng(1)
    image = _disc(hand, background=back).astype(np.float32) / 255
    image = np.clip(image + rng.normal(0, 0.03, image.shape).astype(np.float32), 0, 1)
    sil = silhouette_from_image(image, "threshold")
    assert (sil != (_disc() > 0)).sum() == 0
    fixed = silhouette_from_image(_disc(200, background=50).astype(np.float32) / 255, "threshold", threshold=100)
    assert (fixed == (_disc() > 0)).all()


def test_grey_images_fall_back_to_threshold_and_synth_fields_are_fields(data):
    for cam in ("cam0", "cam1"):
        cv2.imwrite(os.path.join(data, cam, "000000.png"), _disc(180, background=40) + np.eye(H, W, dtype=np.uint8))
    assert Dataset.open(data).choose_methods() == ["threshold", "threshold"]
    with open(os.path.join(data, "synth.json"), "w") as f:
        json.dump({"images": "field"}, f)
    ds = Dataset.open(data)
    assert ds.choose_methods() == ["field", "field"] and not ds.binary
    sil, _ = ds.silhouettes(0)
    assert sil.max() == pytest.approx(181 / 255) and sil.min() == pytest.approx(40 / 255)


def test_undistortion_moves_a_dot_to_its_pinhole_position(tmp_path):
    cams = demo_cameras(1, (60, 80))
    K = cams.K[0].numpy()
    dist = np.array([-1.0, 0.5, 0.0, 0.0, 0.0])
    tc.Cameras(cams.K, cams.R, cams.t, (60, 80), ["cam0"], torch.tensor(dist)[None]).save(
        str(tmp_path / "cameras.json"))
    ideal = np.array([70.0, 9.0])  # pinhole pixel of the dot, near a corner
    normalised = np.linalg.solve(K, [*ideal, 1.0])[:2]
    distorted = cv2.projectPoints(np.array([[*normalised, 1.0]]), np.zeros(3), np.zeros(3), K, dist)[0][0, 0]
    assert np.linalg.norm(distorted - ideal) > 4  # the distortion matters there
    os.makedirs(tmp_path / "cam0")
    image = np.zeros((60, 80), np.uint8)
    cv2.circle(image, tuple(int(round(v * 16)) for v in distorted), 3 * 16, 255, -1, cv2.LINE_8, 4)  # sub-pixel
    cv2.imwrite(str(tmp_path / "cam0" / "000000.png"), image)
    sil, _ = Dataset.open(str(tmp_path)).silhouettes(0)
    rows, cols = np.nonzero(sil[0])
    assert np.hypot(cols.mean() - ideal[0], rows.mean() - ideal[1]) < 1.0


def test_read_image_formats(tmp_path):
    path = str(tmp_path / "a.png")
    cv2.imwrite(path, np.full((4, 5, 4), 255, np.uint8))
    assert read_image(path).shape == (4, 5, 3)
    cv2.imwrite(path, np.full((4, 5), 65535, np.uint16))
    assert read_image(path).dtype == np.float32 and read_image(path).max() == 1.0


@pytest.mark.parametrize("break_it,message", [
    (lambda d: os.remove(os.path.join(d, "cameras.json")), r"cameras\.json: no such file"),
    (lambda d: _edit_cameras(d, lambda c: c["cameras"][1].pop("R")), r"cameras\.json: cameras\[1\]\.R: missing"),
    (lambda d: _edit_cameras(d, lambda c: c["cameras"][0].update(width=-3)), r"cameras\[0\]\.width: expected"),
    (lambda d: _edit_cameras(d, lambda c: c["cameras"][1].update(name="background")), "reserved"),
    (lambda d: os.rename(os.path.join(d, "cam1"), os.path.join(d, "other")),
     r"cam1: camera folder missing \(cameras.json lists camera 'cam1'\)"),
    (lambda d: os.rename(os.path.join(d, "cam1", "000001.png"), os.path.join(d, "cam1", "000007.png")),
     r"cam1: frame files differ from .*cam0: missing 000001\.png; extra 000007\.png"),
    (lambda d: os.remove(os.path.join(d, "cam1", "000001.png")), r"missing 000001\.png$"),
    (lambda d: cv2.imwrite(os.path.join(d, "cam0", "000001.jpg"), _disc()), "two images for frame '000001'"),
    (lambda d: [os.remove(os.path.join(d, "cam0", f)) for f in os.listdir(os.path.join(d, "cam0"))],
     r"cam0: no images"),
])
def test_layout_errors_name_the_file(data, break_it, message):
    break_it(data)
    with pytest.raises(ValueError, match=message) as err:
        Dataset.open(data)
    assert "\n" not in str(err.value)


def _edit_cameras(root, change):
    path = os.path.join(root, "cameras.json")
    with open(path) as f:
        spec = json.load(f)
    change(spec)
    with open(path, "w") as f:
        json.dump(spec, f)


@pytest.mark.parametrize("content,message", [
    (b"", "cannot decode image"), (b"\x89PNG\r\n\x1a\n garbage", "cannot decode image"),
    (None, r"image is 20x10 but cameras.json gives camera 'cam1' 40x30"),
])
def test_image_errors_name_the_file(data, content, message):
    path = os.path.join(data, "cam1", "000001.png")
    if content is None:
        cv2.imwrite(path, np.zeros((10, 20), np.uint8))
    else:
        with open(path, "wb") as f:
            f.write(content)
    ds = Dataset.open(data)
    ds.silhouettes(0)
    with pytest.raises(DataError, match=f"^{path}: {message}"):
        ds.silhouettes(1)


def test_init_json(data):
    hand = tc.HandModel.default()
    ds = Dataset.open(data)
    assert ds.init_state(hand) is None
    path = os.path.join(data, "init.json")
    state = hand.rest_state(1, dtype=torch.float64)
    state[0, 7] = 0.2
    with open(path, "w") as f:
        json.dump({"state": state[0].tolist()}, f)
    assert torch.equal(ds.init_state(hand), state)
    with open(path, "w") as f:
        json.dump({"root_position": [1, 2, 3], "root_rotation": [0.1, 0.2, 0.3]}, f)
    x = ds.init_state(hand, torch.float32)
    assert x.dtype == torch.float32 and x[0, :6].tolist() == pytest.approx([1, 2, 3, 0.1, 0.2, 0.3])
    assert torch.equal(x[0, 6:], hand.rest_state(1, dtype=torch.float32)[0, 6:])
    for bad, message in [({"state": [1, 2]}, r"init.json: state: expected 26 numbers, all finite, got \[1, 2\]"),
                         ({"root_position": [0, "a", 0]}, "root_position: expected 3 numbers, all finite"),
                         ({"position": [0, 0, 0]}, 'expected a "state" or a "root_position" entry')]:
        with open(path, "w") as f:
            json.dump(bad, f)
        with pytest.raises(DataError, match=message):
            ds.init_state(hand)
    with open(path, "w") as f:
        f.write("{")
    with pytest.raises(DataError, match="init.json: invalid JSON at line 1"):
        ds.init_state(hand)


@pytest.mark.parametrize("number", [10 ** 400, float("nan"), float("inf"), float("-inf")],
                         ids=["400 digits", "NaN", "Infinity", "-Infinity"])
@pytest.mark.parametrize("field", ["state", "root_position", "root_rotation"])
def test_init_json_numbers_must_be_finite_doubles(data, field, number):
    hand = tc.HandModel.default()
    values = ({"state": hand.rest_state(1, dtype=torch.float64)[0].tolist()} if field == "state" else
              {"root_position": [0.0, -90.0, 0.0], "root_rotation": [0.0, 0.0, 0.0]})
    values[field][1] = number
    path = os.path.join(data, "init.json")
    with open(path, "w") as f:
        json.dump(values, f)  # NaN and Infinity as Python writes them
    with pytest.raises(DataError) as err:
        Dataset.open(data).init_state(hand)
    message = str(err.value)
    assert message.startswith(f"{path}: {field}: expected ") and "finite" in message and "\n" not in message


def test_data_errors_are_file_errors_and_bad_arguments_are_torchconic_errors(data):
    assert issubclass(DataError, InputFileError)
    with open(os.path.join(data, "synth.json"), "w") as f:
        f.write('{"images": ')
    with pytest.raises(DataError, match=r"synth\.json: invalid JSON at line 1"):
        Dataset.open(data)
    with open(os.path.join(data, "synth.json"), "w") as f:
        json.dump(["field"], f)
    with pytest.raises(DataError, match=r"synth\.json: expected a JSON object"):
        Dataset.open(data)
    os.remove(os.path.join(data, "synth.json"))
    ds = Dataset.open(data)
    for method, threshold in [("edges", None), ("threshold", 300)]:
        with pytest.raises(TorchconicError):
            ds.choose_methods(method, threshold)
    with pytest.raises(TorchconicError, match="unknown silhouette method"):
        silhouette_from_image(np.zeros((H, W), np.float32), "edges")
