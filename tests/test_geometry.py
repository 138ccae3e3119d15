"""Independent geometric check of the hard-mode silhouettes.

The reference below is plain numpy and uses no torchconic code: a pixel (u, v)
of a camera ``x_cam = R X + t`` with intrinsics ``K`` is inside the silhouette
of an ellipsoid ``(X - c)^T S^-1 (X - c) <= 1`` iff the ray from the camera
centre ``o = -R^T t`` with direction ``d = R^T K^-1 [u, v, 1]`` meets the
ellipsoid in front of the camera (``X = o + s d`` with ``s > 0``; the camera
depth of that point is ``s`` because the third entry of ``K^-1 [u, v, 1]`` is 1).
Ellipsoid centres in the images are computed from the dual conic
``C* = P Q* P^T`` (eq. 15) with numpy, too.

Scenes: about ten seeded scenes, two cameras each (normal, wide-angle and
off-centre intrinsics, arbitrary rotations), several overlapping ellipsoids of
radii 5-40 mm, some of whose images cross the image border, plus scenes with an
elongated ellipsoid close to the camera's principal plane (a valid ellipsoid
whose image is a huge ellipse whose centre lies far outside the image).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchconic as tc

pytestmark = pytest.mark.usefixtures("backend")  # every test on the torch path and on the C kernel

METHODS = ["culled", "dense"]
SIZES = [(120, 160), (150, 200), (180, 240), (240, 320)]
NUM_RANDOM_SCENES = 10


# ---------------------------------------------------------------------------- numpy reference
def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def intrinsics(rng: np.random.Generator, kind: str, H: int, W: int) -> np.ndarray:
    """Pinhole K: 'normal' (fov ~50 deg), 'wide' (fov 100-120 deg) or 'offcentre' (principal point moved)."""
    fov = {"normal": rng.uniform(45, 55), "wide": rng.uniform(100, 120), "offcentre": rng.uniform(50, 70)}[kind]
    f = (W / 2) / math.tan(math.radians(fov) / 2)
    cu, cv = (W - 1) / 2, (H - 1) / 2
    skew = 0.0
    if kind == "offcentre":
        cu += rng.choice([-1, 1]) * rng.uniform(0.15, 0.3) * W
        cv += rng.choice([-1, 1]) * rng.uniform(0.15, 0.3) * H
        skew = rng.uniform(-2, 2)
    aspect = rng.uniform(0.95, 1.05)
    return np.array([[f, skew, cu], [0.0, f * aspect, cv], [0.0, 0.0, 1.0]])


def camera_centre(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return -R.T @ t


def backproject(K, R, t, u, v, z) -> np.ndarray:
    """World point of camera depth z seen at pixel (u, v)."""
    x_cam = z * np.linalg.solve(K, np.array([u, v, 1.0]))
    return R.T @ (x_cam - t)


def shape_matrix(radii: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    return rotation @ np.diag(radii ** 2) @ rotation.T


def reference_valid(R, t, center, shape) -> bool:
    """The whole ellipsoid is in front of the camera: its nearest point along the optical axis has z > 0.

    The support function of an ellipsoid in direction n is n.c + sqrt(n^T S n); along n = -R[2] (camera -z)
    this says z_min = z_c - sqrt(R[2] S R[2]^T).
    """
    z_c = R[2] @ center + t[2]
    return bool(z_c - math.sqrt(R[2] @ shape @ R[2]) > 0)


def reference_masks(K, R, t, centers, shapes, H, W) -> np.ndarray:
    """(E, H, W) bool: the pixel's ray meets ellipsoid e at positive depth."""
    o = camera_centre(R, t)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    m = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)
    d = np.linalg.solve(K, m.T).T @ R  # rows R^T K^-1 m
    masks = []
    for c, S in zip(centers, shapes):
        M = np.linalg.inv(S)
        oc = o - c
        a = np.einsum("ni,ij,nj->n", d, M, d)
        b = d @ (M @ oc)
        cc = oc @ M @ oc - 1.0
        disc = b * b - a * cc
        far = (-b + np.sqrt(np.maximum(disc, 0.0))) / a  # the larger root: the exit point
        masks.append(((disc >= 0) & (far > 0)).reshape(H, W))
    return np.array(masks)


def reference_ellipse(K, R, t, center, shape):
    """Centre and semi-axes of the image ellipse, from C* = P Q* P^T (eq. 15) in numpy."""
    P = K @ np.concatenate([R, t[:, None]], axis=1)
    Q = np.block([[shape - np.outer(center, center), -center[:, None]], [-center[None, :], -np.ones((1, 1))]])
    C = P @ Q @ P.T
    m0 = C[:2, 2] / C[2, 2]
    Cn = C / -C[2, 2]  # [[Sigma - m0 m0^T, -m0], [-m0^T, -1]]
    sigma = Cn[:2, :2] + np.outer(m0, m0)
    semi_axes = np.sqrt(np.linalg.eigvalsh(sigma))
    return m0, semi_axes


def dual_quadric(center, shape) -> np.ndarray:
    return np.block([[shape - np.outer(center, center), -center[:, None]], [-center[None, :], -np.ones((1, 1))]])


# ---------------------------------------------------------------------------- scenes
class Scene:
    def __init__(self, name, H, W, Ks, Rs, ts, centers, shapes):
        self.name, self.H, self.W = name, H, W
        self.Ks, self.Rs, self.ts = np.array(Ks), np.array(Rs), np.array(ts)
        self.centers, self.shapes = np.array(centers), np.array(shapes)

    def cameras(self) -> tc.Cameras:
        return tc.Cameras(torch.tensor(self.Ks), torch.tensor(self.Rs), torch.tensor(self.ts), (self.H, self.W))

    def dual_quadrics(self) -> torch.Tensor:
        return torch.tensor(np.array([dual_quadric(c, S) for c, S in zip(self.centers, self.shapes)]))[None]

    def __repr__(self):
        return self.name


def random_scene(seed: int) -> Scene:
    rng = np.random.default_rng(1000 + seed)
    H, W = SIZES[seed % len(SIZES)]
    kinds = ["normal", "wide", "offcentre"]
    K0 = intrinsics(rng, kinds[seed % 3], H, W)
    R0 = random_rotation(rng)
    o0 = rng.uniform(-400, 400, size=3)  # anywhere, not at the origin
    t0 = -R0 @ o0
    centers, shapes = [], []

    def add(u, v, z, radii):
        centers.append(backproject(K0, R0, t0, u, v, z))
        shapes.append(shape_matrix(radii, random_rotation(rng)))

    # A big ellipsoid near the middle: minor semi-axis of its image well above 25 px.
    radii = rng.uniform(25, 40, size=3)
    z = max(K0[0, 0] * radii.min() / rng.uniform(32, 45), 1.3 * radii.max())
    add(rng.uniform(0.35, 0.65) * W, rng.uniform(0.35, 0.65) * H, z, radii)
    # Two clusters of overlapping ellipsoids: one on the image border, one anywhere in the image.
    side = rng.integers(4)
    border_uv = [(rng.uniform(-0.1, 0.1) * W, rng.uniform(0, 1) * H),
                 (rng.uniform(0.9, 1.1) * W, rng.uniform(0, 1) * H),
                 (rng.uniform(0, 1) * W, rng.uniform(-0.1, 0.1) * H),
                 (rng.uniform(0, 1) * W, rng.uniform(0.9, 1.1) * H)]
    for (u, v) in [border_uv[side], (rng.uniform(0.1, 0.9) * W, rng.uniform(0.1, 0.9) * H)]:
        z = rng.uniform(150, 450)
        for _ in range(int(rng.integers(2, 4))):
            radii = rng.uniform(5, 40, size=3)
            spread = K0[0, 0] * 20 / z  # ~20 mm apart: the members overlap
            add(u + rng.uniform(-spread, spread), v + rng.uniform(-spread, spread),
                max(z + rng.uniform(-20, 20), 1.5 * radii.max()), radii)
    # A second camera, another kind, arbitrary rotation, looking at the middle of the ellipsoids.
    K1 = intrinsics(rng, kinds[(seed + 1) % 3], H, W)
    R1 = random_rotation(rng)
    o1 = np.mean(centers, axis=0) - rng.uniform(350, 550) * R1[2]
    return Scene(f"random{seed}", H, W, [K0, K1], [R0, R1], [t0, -R1 @ o1], centers, shapes)


def near_plane_scene(variant: int) -> Scene:
    """Wide-angle camera; elongated ellipsoids a few mm in front of the principal plane reach into the image.

    Their images are valid ellipses, but huge, with centres hundreds to thousands of pixels outside the image.
    """
    H, W = (120, 160) if variant == 0 else (150, 200)
    f = (W / 2) / math.tan(math.radians(110) / 2)
    K = np.array([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(77 + variant)
    R = random_rotation(rng)
    o = rng.uniform(-300, 300, size=3)
    t = -R @ o
    centers, shapes = [], []
    # (tilt of the long axis away from the principal plane, centre (x, z) in the camera frame); the long
    # axis points from the centre, outside the field of view, towards the optical axis.
    placements = [(0.3, -25.0, 15.0), (0.5, 30.0, 20.0)] if variant == 0 else [(0.3, -35.0, 13.0), (0.3, 25.0, 15.0)]
    for theta, x, z in placements:
        axis = np.array([-math.copysign(math.cos(theta), x), 0.0, math.sin(theta)])
        rot_cam = np.stack([axis, [0.0, 1.0, 0.0], np.cross(axis, [0.0, 1.0, 0.0])], axis=1)
        shapes.append(R.T @ shape_matrix(np.array([40.0, 10.0, 5.0]), rot_cam) @ R)
        centers.append(R.T @ (np.array([x, 0.0, z]) - t))
    # and an ordinary ellipsoid in the middle
    centers.append(backproject(K, R, t, W / 2, H / 2, 120.0))
    shapes.append(shape_matrix(np.array([20.0, 15.0, 30.0]), random_rotation(rng)))
    return Scene(f"near_plane{variant}", H, W, [K], [R], [t], centers, shapes)


SCENES = [random_scene(s) for s in range(NUM_RANDOM_SCENES)] + [near_plane_scene(0), near_plane_scene(1)]


def render(scene: Scene, method: str) -> np.ndarray:
    alpha = tc.render_dual_quadrics(scene.dual_quadrics(), scene.cameras(), tau=0.0, method=method)
    assert alpha.shape == (1, len(scene.Ks), scene.H, scene.W)
    return alpha[0].numpy()


# ---------------------------------------------------------------------------- tests
def test_scenes_cover_the_cases():
    """The scenes do what the docstring says: border crossings, overlaps, invalid-free camera 0, big images."""
    for scene in SCENES:
        K, R, t = scene.Ks[0], scene.Rs[0], scene.ts[0]
        assert all(reference_valid(R, t, c, S) for c, S in zip(scene.centers, scene.shapes)), scene
        masks = reference_masks(K, R, t, scene.centers, scene.shapes, scene.H, scene.W)
        union = masks.any(0)
        border = np.concatenate([union[0], union[-1], union[:, 0], union[:, -1]])
        assert border.any(), f"{scene}: no image touches the border"
        assert (masks.sum(0) >= 2).any() or scene.name.startswith("near"), f"{scene}: no overlap"
    for scene in SCENES[NUM_RANDOM_SCENES:]:
        K, R, t = scene.Ks[0], scene.Rs[0], scene.ts[0]
        for c, S in zip(scene.centers[:2], scene.shapes[:2]):
            m0, _ = reference_ellipse(K, R, t, c, S)
            assert abs(m0[0] - scene.W / 2) > scene.H + scene.W, (scene, m0)  # centre far outside
            assert reference_masks(K, R, t, [c], [S], scene.H, scene.W).sum() > 1000


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("scene", SCENES, ids=repr)
def test_hard_mask_matches_ray_casting(scene, method):
    alpha = render(scene, method)
    cams = scene.cameras()
    proj = tc.project_ellipsoids(torch.tensor(scene.centers)[None], torch.tensor(scene.shapes)[None],
                                 cams.K, cams.R, cams.t)
    for k in range(len(scene.Ks)):
        K, R, t = scene.Ks[k], scene.Rs[k], scene.ts[k]
        valid = np.array([reference_valid(R, t, c, S) for c, S in zip(scene.centers, scene.shapes)])
        assert proj.valid[0, k].numpy().tolist() == valid.tolist(), f"{scene} camera {k}"
        masks = reference_masks(K, R, t, scene.centers[valid], scene.shapes[valid], scene.H, scene.W)
        ref = masks.any(0)
        got = alpha[k] > 0
        assert np.isfinite(alpha[k]).all() and alpha[k].min() >= 0 and alpha[k].max() <= 1
        union = int((ref | got).sum())
        assert union > 0
        wrong = int((ref != got).sum())
        # Only pixels within float rounding of a contour may differ: at most 0.1% of the union.
        assert wrong <= 1e-3 * union, (
            f"{scene} camera {k} ({method}): {wrong} of {union} pixels differ "
            f"({int((ref & ~got).sum())} missing, {int((got & ~ref).sum())} extra)")


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("scene", SCENES, ids=repr)
def test_alpha_is_one_at_ellipse_centres(scene, method):
    """alpha >= 1 - 1e-3 at the pixel nearest to the centre of every image ellipse of minor semi-axis >= 25 px.

    Why the bound holds: the nearest pixel centre is at most half a pixel away in u and in v, so the offset d
    has |d| <= sqrt(0.5) ~ 0.71 px. The conic's own value there is 1 - d^T Sigma^-1 d >= 1 - |d|^2 / b^2
    (b the minor semi-axis, b^2 the smallest eigenvalue of Sigma) >= 1 - 0.5 / 625 = 1 - 8e-4, and the hard
    max over conics can only be larger.
    """
    alpha = render(scene, method)
    checked = 0
    for k in range(len(scene.Ks)):
        K, R, t = scene.Ks[k], scene.Rs[k], scene.ts[k]
        for c, S in zip(scene.centers, scene.shapes):
            if not reference_valid(R, t, c, S):
                continue
            m0, semi = reference_ellipse(K, R, t, c, S)
            j, i = int(round(m0[0])), int(round(m0[1]))
            if semi.min() < 25 or not (0 <= i < scene.H and 0 <= j < scene.W):
                continue
            assert alpha[k, i, j] >= 1 - 1e-3, f"{scene} camera {k}: alpha {alpha[k, i, j]} at centre {m0}"
            checked += 1
    assert alpha.max() <= 1
    if not scene.name.startswith("near"):
        assert checked >= 1, f"{scene}: no ellipse with minor semi-axis >= 25 px"


# ---------------------------------------------------------------------------- excluded ellipsoids
def excluded_scene(seed: int):
    """One visible ellipsoid and four that do not project to an ellipse, given in the camera frame."""
    rng = np.random.default_rng(500 + seed)
    H, W = 120, 160
    K = intrinsics(rng, ["normal", "wide", "offcentre"][seed % 3], H, W)
    R = random_rotation(rng)
    o = rng.uniform(-300, 300, size=3)
    t = -R @ o
    cam = [  # (centre in the camera frame, radii, why)
        (np.array([0.0, 0.0, 150.0]), np.array([30.0, 20.0, 25.0]), "visible"),
        (np.array([10.0, -20.0, -200.0]), np.array([20.0, 30.0, 10.0]), "behind the camera"),
        (np.array([5.0, 3.0, 2.0]), np.array([30.0, 25.0, 20.0]), "contains the camera centre"),
        (np.array([100.0, 0.0, 10.0]), np.array([40.0, 10.0, 15.0]), "crosses the principal plane, centre in front"),
        (np.array([-60.0, 30.0, -5.0]), np.array([20.0, 20.0, 20.0]), "crosses the principal plane, centre behind"),
    ]
    centers, shapes = [], []
    for c_cam, radii, _ in cam:
        centers.append(R.T @ (c_cam - t))
        shapes.append(shape_matrix(radii, random_rotation(rng)))
    scene = Scene(f"excluded{seed}", H, W, [K], [R], [t], centers, shapes)
    return scene, [why for *_, why in cam]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("seed", range(3))
def test_excluded_ellipsoids(seed, method):
    scene, why = excluded_scene(seed)
    K, R, t = scene.Ks[0], scene.Rs[0], scene.ts[0]
    ref_valid = [reference_valid(R, t, c, S) for c, S in zip(scene.centers, scene.shapes)]
    assert ref_valid == [True, False, False, False, False]
    cams = scene.cameras()
    Q = scene.dual_quadrics()
    proj = tc.project_ellipsoids(torch.tensor(scene.centers)[None], torch.tensor(scene.shapes)[None],
                                 cams.K, cams.R, cams.t)
    assert proj.valid[0, 0].tolist() == ref_valid
    for field in proj:
        assert torch.isfinite(field.double()).all()
    full = tc.render_dual_quadrics(Q, cams, method=method)
    alone = tc.render_dual_quadrics(Q[:, :1], cams, method=method)
    assert torch.isfinite(full).all()
    assert torch.equal(full, alone)
    ref = reference_masks(K, R, t, scene.centers[:1], scene.shapes[:1], scene.H, scene.W)[0]
    assert (alone[0, 0].numpy() > 0).sum() > 100
    assert ((alone[0, 0].numpy() > 0) != ref).sum() <= 1e-3 * ref.sum()
    for e in range(1, 5):
        img = tc.render_dual_quadrics(Q[:, e:e + 1], cams, method=method)
        assert torch.isfinite(img).all()
        assert (img == 0).all(), f"{why[e]}: non-zero image"
    # No NaN reaches a gradient, in any mode, and the excluded ellipsoids get exactly zero gradient.
    for tau, edge in [(0.0, 0.0), (0.05, 0.0), (0.05, 0.2)]:
        Qg = Q.clone().requires_grad_(True)
        out = tc.render_dual_quadrics(Qg, cams, tau=tau, edge_width=edge, method=method)
        (grad,) = torch.autograd.grad((out * torch.rand_like(out)).sum(), Qg)
        assert torch.isfinite(grad).all(), (tau, edge)
        assert (grad[0, 1:] == 0).all(), (tau, edge)
        assert grad[0, 0].abs().sum() > 0
