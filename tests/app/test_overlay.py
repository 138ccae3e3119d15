import os

import cv2
import numpy as np
import pytest
import torch

import torchconic as tc
from torchconic.app.dataset import Dataset
from torchconic.app.overlay import as_bgr, draw_label, draw_model, ellipsoid_colours, raycast, write_overlays
from torchconic.app.poses import read_records
from torchconic.app.synth import demo_cameras, synthesize


@pytest.fixture(scope="module")
def hand():
    return tc.HandModel.default()


def test_raycast_covers_exactly_the_rendered_silhouette(hand):
    cams = demo_cameras(2, (60, 80))
    x = hand.rest_state(1, dtype=torch.float64)
    image = raycast(hand.dual_quadrics(x)[0], cams, ellipsoid_colours(hand))
    assert image.shape == (2, 60, 80, 3) and image.dtype == np.uint8
    with torch.no_grad():
        silhouette = (tc.SilhouetteRenderer(hand, cams)(x)[0] > 0).numpy()
    covered = (image != image[0, 0, 0]).any(-1)
    assert (covered != silhouette).mean() < 0.002  # ray hits = conic interiors (pixel centres on a contour aside)
    masked = raycast(hand.dual_quadrics(x)[0], cams, ellipsoid_colours(hand), masks=silhouette)
    assert np.abs(masked.astype(int) - image).max() <= 1


def test_raycast_shades_a_sphere_brightest_facing_the_camera():
    cams = demo_cameras(1, (41, 41))
    f64 = dict(dtype=torch.float64)
    Q = tc.ellipsoid_dual_quadric(torch.zeros(1, 3, **f64), torch.full((1, 3), 150.0, **f64), torch.eye(3, **f64)[None])
    image = raycast(Q, cams, torch.ones(1, 3, dtype=torch.float64))[0, :, :, 0].astype(int)
    rows, cols = np.nonzero(image > 40)
    assert abs(rows.mean() - 20) < 1.5 and abs(cols.mean() - 20) < 1.0
    assert image[20, 20] > image[20, 20 + 8] > image[20, 20 + 13] > 40 and image[20, 20] >= 200


def test_write_overlays_pngs_and_videos(hand, tmp_path):
    data = str(tmp_path / "data")
    synthesize(data, hand, "pinch", 2, 3, (60, 80), binary=True)
    records, _ = read_records(os.path.join(data, "ground_truth.jsonl"))
    records[1]["tracked"] = False
    written = write_overlays(Dataset.open(data), records, hand, str(tmp_path / "out"), fps=10)
    assert len(written["png"]) == 6 and len(written["mp4"]) == 2
    panel = cv2.imread(str(tmp_path / "out" / "overlay" / "cam1" / "000002.png"))
    assert panel.shape == (240, 640, 3)  # input | shaded view, drawn 4x larger than 80x60
    left, right = panel[:, :320], panel[:, 320:]
    green = (left[..., 1] > 180) & (left[..., 0] < 80) & (left[..., 2] < 80)
    assert green.sum() > 200  # the model's outline
    assert (right != right[-1, -1]).any(-1).mean() > 0.05  # the shaded hand
    untracked = cv2.imread(str(tmp_path / "out" / "overlay" / "cam0" / "000001.png"))[:, :320]
    assert ((untracked[..., 2] > 180) & (untracked[..., 1] < 80)).sum() > 200  # drawn in red
    for path in written["mp4"]:
        video = cv2.VideoCapture(path)
        assert video.isOpened() and int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
        assert int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 640
        video.release()


def test_the_drawing_helpers(hand):
    """as_bgr makes any input image BGR uint8 at an integer scale; draw_model draws the outline in green
    (red when not tracked) and the ellipses on it, in place; draw_label writes in the top left corner."""
    grey = np.linspace(0, 1, 12 * 16).reshape(12, 16)
    bgr = as_bgr(grey, 2)
    assert bgr.shape == (24, 32, 3) and bgr.dtype == np.uint8 and bgr[0, 0, 0] == 0 and bgr[-1, -1, 2] == 255
    assert as_bgr(np.dstack([grey] * 3)).shape == (12, 16, 3)
    cameras = demo_cameras(1, (120, 160))
    renderer = tc.SilhouetteRenderer(hand, cameras)
    x = hand.rest_state(1, dtype=torch.float64)
    with torch.no_grad():
        outline = (renderer(x)[0, 0] > 0).numpy()
        conics = renderer.conics(x)
    one = (conics.center[0, 0].numpy(), conics.covariance[0, 0].numpy(), conics.valid[0, 0].numpy())
    for tracked, colour in ((True, (0, 220, 0)), (False, (0, 0, 230))):
        image = np.zeros((120, 160, 3), np.uint8)
        draw_model(image, one, outline, tracked)
        assert (image == colour).all(-1).sum() > 50  # the outline
        assert (image == (200, 200, 0)).all(-1).any()  # an ellipse
        assert not image[~_dilated(outline)].any()  # nothing far from the model
    image = np.zeros((40, 120, 3), np.uint8)
    draw_label(image, "camera 0")
    assert image[:20, :80].any() and not image[25:].any()


def _dilated(mask):
    return cv2.dilate(mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
