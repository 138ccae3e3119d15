"""Video files as cameras (torchconic.app.dataset): decoding, frame offsets, unequal lengths, seeking, fit."""
import json
import logging
import os

import cv2
import numpy as np
import pytest

from torchconic.app import cli
from torchconic.app.dataset import DataError, Dataset, VideoReader
from torchconic.app.poses import POSE_KEYS, read_records
from torchconic.cameras import demo_cameras

H, W = 60, 80
FOURCC = "mp4v"  # OpenCV's own MPEG-4 encoder, in every opencv-python build (the overlay videos use it too)


def _write_video(path, images, fps=25.0):
    """Write grey uint8 images (H, W) as an MP4 (lossy: decoded masks are grey at their edges)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*FOURCC), fps, (images[0].shape[1], images[0].shape[0]))
    assert writer.isOpened(), f"OpenCV cannot write {FOURCC} videos"
    for image in images:
        writer.write(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
    writer.release()


def _mask(k):
    """Frame ``k`` of the test pattern: a disc whose centre moves 2 px right per frame, and a bar."""
    image = np.zeros((H, W), np.uint8)
    cv2.circle(image, (12 + 2 * k, 30), 8, 255, -1)
    cv2.rectangle(image, (50, 8), (70, 14), 255, -1)
    return image


def _folder(root, offsets=(0, 0), counts=(12, 12), inside=False):
    """A data folder of two cameras, each a video of the pattern; camera c's video frame ``f + offsets[c]``
    shows frame ``f`` (the frames before are blank)."""
    cameras = demo_cameras(2, (H, W))
    cameras.frame_offsets = list(offsets)
    cameras.save(os.path.join(root, "cameras.json"))
    for name, offset, count in zip(cameras.names, offsets, counts):
        images = [np.zeros((H, W), np.uint8)] * offset + [_mask(k) for k in range(count - offset)]
        if inside:
            os.makedirs(os.path.join(root, name))
        _write_video(os.path.join(root, name, "video.mp4") if inside else os.path.join(root, f"{name}.mp4"), images)
    return str(root)


def _edge_band(mask, width=2):
    """Pixels within ``width`` of the mask's boundary: where a lossy codec's blur may move a threshold."""
    kernel = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
    m = mask.astype(np.uint8)
    return cv2.dilate(m, kernel) != cv2.erode(m, kernel)


@pytest.mark.parametrize("inside", [False, True], ids=["cam0.mp4", "cam0/video.mp4"])
def test_video_frames_decode_to_their_masks(tmp_path, inside, caplog):
    ds = Dataset.open(_folder(tmp_path, inside=inside))
    assert ds.frames == [f"{k:06d}" for k in range(12)] and len(ds) == 12
    path = os.path.join(tmp_path, "cam1", "video.mp4") if inside else os.path.join(tmp_path, "cam1.mp4")
    assert ds.files[1][7] == f"{path}#7"
    with caplog.at_level(logging.INFO, logger="torchconic"):
        assert ds.choose_methods() == ["threshold", "threshold"]  # the codec's grey edges: not a binary mask
    for f in range(12):
        sil, empty = ds.silhouettes(f)
        assert sil.shape == (2, H, W) and empty == []
        truth = _mask(f) > 0
        for c in range(2):
            wrong = (sil[c] > 0) != truth
            assert not (wrong & ~_edge_band(truth)).any(), (f, c)  # only the codec's blurred edges differ
    assert [v.seeks for v in ds.videos] == [0, 0]  # read in order: never a seek


def test_frame_offsets_align_the_streams_and_unequal_lengths_end_at_the_shortest(tmp_path, caplog):
    root = _folder(tmp_path, offsets=(0, 3), counts=(12, 12))
    with caplog.at_level(logging.WARNING, logger="torchconic"):
        ds = Dataset.open(root)
    assert len(ds) == 9  # cam1 has 12 - 3 frames after its offset
    assert "video streams of unequal length end at the shortest, 9 frames: cam0 12, cam1 9 (after offset 3)" \
        in caplog.text
    assert ds.files[1][0].endswith("cam1.mp4#3") and ds.files[0][0].endswith("cam0.mp4#0")
    for f in (0, 4, 8):
        sil, _ = ds.silhouettes(f)
        for c in range(2):
            disc = sil[c][:, :45] > 0  # the moving disc only (the bar is at x >= 50)
            assert abs(np.nonzero(disc)[1].mean() - (12 + 2 * f)) < 0.5, (f, c)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="torchconic"):
        Dataset.open(_folder(tmp_path / "equal", offsets=(2, 2), counts=(12, 12)))
    assert "unequal" not in caplog.text


def test_reading_seeks_only_when_a_frame_is_not_ahead(tmp_path):
    root = _folder(tmp_path)
    ds = Dataset.open(root).select(slice(1, None, 3))
    assert ds.frames == ["000001", "000004", "000007", "000010"] and ds.files[0][1].endswith("cam0.mp4#4")
    for f in range(len(ds)):
        sil, _ = ds.silhouettes(f)
        disc = sil[0][:, :45] > 0
        assert abs(np.nonzero(disc)[1].mean() - (12 + 2 * (1 + 3 * f))) < 0.5
    assert [v.seeks for v in ds.videos] == [0, 0]  # gaps of 3 frames are decoded through
    reader = VideoReader(os.path.join(root, "cam0.mp4"))
    assert reader.count == 12 and reader.size == (H, W)
    order = [5, 6, 6, 2, 11, 0]
    frames = [reader.read(k) for k in order]
    assert reader.seeks == 2  # 5 and 6 forward (6 again: kept), back to 2: a seek, 11 forward, 0: a seek
    for k, frame in zip(order, frames):
        assert frame.shape == (H, W, 3) and frame.dtype == np.float32
        disc = frame[:, :45, 0] > 0.5
        assert abs(np.nonzero(disc)[1].mean() - (12 + 2 * k)) < 0.5, k
    with pytest.raises(DataError, match=r"cam0.mp4#12: no such frame \(the video has 12\)"):
        reader.read(12)
    reader.close()


def _write_json(path, change):
    with open(path) as f:
        spec = json.load(f)
    change(spec)
    with open(path, "w") as f:
        json.dump(spec, f)


BAD_LAYOUTS = [
    (lambda d: os.makedirs(os.path.join(d, "cam0")) or cv2.imwrite(os.path.join(d, "cam0", "000000.png"), _mask(0)),
     r"camera 'cam0' is given twice, as cam0.mp4 and as the folder .*cam0; keep one"),
    (lambda d: os.rename(os.path.join(d, "cam1.mp4"), os.path.join(d, "other.mp4")),
     r"cam1: camera folder missing \(cameras.json lists camera 'cam1'\), nor is there a video cam1.mp4"),
    (lambda d: (os.remove(os.path.join(d, "cam1.mp4")), os.makedirs(os.path.join(d, "cam1")),
                cv2.imwrite(os.path.join(d, "cam1", "000000.png"), _mask(0))),
     r": cameras cam0 are videos but cam1 image folders; give every camera the same kind"),
    (lambda d: open(os.path.join(d, "cam0.avi"), "wb").close(),
     r": two videos for camera 'cam0': cam0.avi and cam0.mp4"),
    (lambda d: open(os.path.join(d, "cam0.mp4"), "wb").write(b"not a video at all"),
     r"cam0.mp4: cannot open video \(corrupt, or a codec"),
    (lambda d: _write_json(os.path.join(d, "cameras.json"), lambda s: [c.update(width=40) for c in s["cameras"]]),
     r"cam0.mp4: video is 80x60 but cameras.json gives camera 'cam0' 40x60"),
    (lambda d: _write_json(os.path.join(d, "cameras.json"), lambda s: s["cameras"][0].update(frame_offset=12)),
     r"cam0.mp4: 12 frames, none left after the frame_offset 12 that cameras.json gives camera 'cam0'"),
]


@pytest.mark.parametrize("break_it, message", BAD_LAYOUTS)
def test_bad_video_layouts_give_one_line_naming_the_file(tmp_path, break_it, message):
    root = _folder(tmp_path)
    break_it(root)
    with pytest.raises(DataError, match=message) as err:
        Dataset.open(root)
    assert "\n" not in str(err.value)


def test_folder_videos_must_be_alone(tmp_path):
    root = _folder(tmp_path, inside=True)
    _write_video(os.path.join(root, "cam0", "second.mp4"), [_mask(0)])
    with pytest.raises(DataError, match=r"cam0: two videos, second.mp4 and video.mp4; a camera folder holds one"):
        Dataset.open(root)
    os.remove(os.path.join(root, "cam0", "second.mp4"))
    cv2.imwrite(os.path.join(root, "cam0", "000000.png"), _mask(0))
    with pytest.raises(DataError, match=r"cam0: holds both images and a video \(video.mp4\); keep one"):
        Dataset.open(root)


def test_a_video_ending_before_its_stated_length_names_the_frame(tmp_path):
    root = _folder(tmp_path)
    ds = Dataset.open(root)
    ds.videos[0].count = 20  # a container stating more frames than it holds
    with pytest.raises(DataError, match=r"cam0.mp4#15: cannot decode video frame 15 \(the file ends early"):
        ds.videos[0].read(15)


def _video_data(root, capsys):
    """A 3-frame synthetic sequence (2 cameras, 80x60, binary) with its cameras as MP4s; cam1's video
    starts one frame earlier (frame_offset 1)."""
    images = root / "images"
    assert cli.main(["synth", str(images), "--cameras", "2", "--frames", "3", "--size", "80x60", "--binary",
                     "--gesture", "pinch", "--seed", "3"]) == 0
    data = root / "video"
    data.mkdir()
    with open(images / "cameras.json") as f:
        spec = json.load(f)
    spec["cameras"][1]["frame_offset"] = 1
    with open(data / "cameras.json", "w") as f:
        json.dump(spec, f)
    for name, lead in (("cam0", 0), ("cam1", 1)):
        frames = [cv2.imread(str(images / name / f"{k:06d}.png"), cv2.IMREAD_GRAYSCALE) for k in range(3)]
        _write_video(data / f"{name}.mp4", [np.zeros_like(frames[0])] * lead + frames)
    capsys.readouterr()
    return images, data


def test_fit_runs_on_a_video_data_folder_and_resumes(tmp_path, capsys):
    images, data = _video_data(tmp_path, capsys)
    out = tmp_path / "fit"
    # Frame by frame (no refinement: its windows resume whole, tests/app/test_tracking.py).
    status = cli.main(["fit", str(data), str(out), "--iterations", "2", "--smoothness", "none"])
    _, err = capsys.readouterr()
    assert status == 0, err
    assert "silhouettes of cam0: threshold by Otsu's method" in err
    records = read_records(str(out / "poses.jsonl"), POSE_KEYS)[0]
    assert [r["frame"] for r in records] == ["000000", "000001", "000002"] and all(r["tracked"] for r in records)
    assert min(min(r["iou"]) for r in records) > 0.5  # the model covers the decoded silhouettes
    # Resume: the first two frames kept, the third fitted again, the same poses as the whole run.
    full = (out / "poses.jsonl").read_text()
    (out / "poses.jsonl").write_text("".join(full.splitlines(keepends=True)[:2]))
    status = cli.main(["fit", str(data), str(out), "--iterations", "2", "--smoothness", "none", "--resume"])
    _, err = capsys.readouterr()
    assert status == 0 and "resuming after 2 frames" in err
    assert (out / "poses.jsonl").read_text() == full
    status = cli.main(["fit", str(data), str(tmp_path / "part"), "--iterations", "2", "--start", "1", "--step", "2"])
    assert status == 0
    assert [r["frame"] for r in read_records(str(tmp_path / "part" / "poses.jsonl"), POSE_KEYS)[0]] == ["000001"]


def test_background_subtraction_of_colour_video_frames_against_a_grey_background(tmp_path):
    root = _folder(tmp_path)
    os.makedirs(os.path.join(root, "background"))
    for name in ("cam0", "cam1"):
        cv2.imwrite(os.path.join(root, "background", f"{name}.png"), np.zeros((H, W), np.uint8))  # grey, (H, W)
    ds = Dataset.open(root)
    assert ds.choose_methods() == ["background", "background"]
    sil, _ = ds.silhouettes(4)
    truth = _mask(4) > 0
    opened = cv2.morphologyEx(truth.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    assert not (((sil[0] > 0) != opened) & ~_edge_band(truth)).any()
