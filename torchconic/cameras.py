"""Calibrated pinhole camera sets, their JSON file format and conversions to kornia and OpenCV.

Example:
    >>> cams = Cameras.around(distance=500.0, num_cameras=4, image_size=(240, 320))
    >>> cams.project_points(torch.zeros(3, dtype=torch.float64)).shape
    torch.Size([4, 2])
"""
from __future__ import annotations

import functools
import json
import math
import operator
import os
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import torch

from .check import check_shape
from .errors import InputFileError, TorchconicError
from .jsonfile import numbers, read_json

if TYPE_CHECKING:  # kornia is imported where a conversion needs it, not with the library
    from kornia.geometry.camera import PinholeCamera

__all__ = ["CameraFileError", "Cameras", "demo_cameras"]

_DIST_LENGTHS = (4, 5, 8, 12, 14)  # the OpenCV distortion models


class CameraFileError(InputFileError):
    """A camera file cannot be read; the one-line message names the file and the field."""


def _as_float_tensors(*values: Any) -> tuple:
    """Turn values into tensors of one floating dtype and device (``None`` stays ``None``).

    Floating tensors keep their (promoted) dtype and the first tensor gives the device; when no
    floating tensor is given, everything becomes float64.
    """
    tensors = [v for v in values if isinstance(v, torch.Tensor)]
    floating = [v.dtype for v in tensors if v.is_floating_point()]
    dtype = functools.reduce(torch.promote_types, floating) if floating else torch.float64
    device = tensors[0].device if tensors else None
    # np.asarray first: torch.as_tensor is very slow on lists of arrays (cv2.calibrateCamera's rvecs).
    return tuple(None if v is None else torch.as_tensor(v if isinstance(v, torch.Tensor) else np.asarray(v),
                                                        dtype=dtype, device=device) for v in values)


def _rotation_tolerance(dtype: torch.dtype) -> float:
    # 1e-6 in double and single precision; half precision cannot store a rotation that well.
    return max(1e-6, 10 * torch.finfo(dtype).eps)


def _rotation_error(R: torch.Tensor) -> torch.Tensor:
    """Largest of ``|R^T R - I|`` and ``|det R - 1|`` for each ``(*, 3, 3)`` matrix, in float64."""
    R = R.detach().to(torch.float64)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    ortho = (R.transpose(-1, -2) @ R - eye).abs().amax(dim=(-2, -1))
    return torch.maximum(ortho, (torch.linalg.det(R) - 1).abs())


def _image_size(size: Any) -> tuple[int, int]:
    """Check an ``(H, W)`` pair of positive integers (bools and floats are refused)."""
    try:
        height, width = size
        if isinstance(height, bool) or isinstance(width, bool):
            raise TypeError
        height, width = operator.index(height), operator.index(width)
    except (TypeError, ValueError):
        raise TorchconicError(f"image_size: expected (H, W) integers, got {size!r}") from None
    if height <= 0 or width <= 0:
        raise TorchconicError(f"image_size: expected positive (H, W), got {(height, width)}")
    return height, width


def _frame_offsets(offsets: Sequence[int] | None, num: int) -> list[int]:
    """Check ``num`` non-negative integer frame offsets (bools and floats are refused); None: all 0."""
    if offsets is None:
        return [0] * num
    try:
        checked = [None if isinstance(o, bool) else operator.index(o) for o in offsets]
    except TypeError:
        checked = [None]
    if len(checked) != num or any(o is None or o < 0 for o in checked):
        raise TorchconicError(f"frame_offsets: expected {num} non-negative integers, got {offsets!r}")
    return checked


def _first(mask: torch.Tensor) -> int | None:
    """Index of the first true entry of a 1-D mask, or ``None``."""
    hits = mask.nonzero()
    return int(hits[0]) if len(hits) else None


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True)


def _opencv_vectors(v: torch.Tensor, name: str) -> torch.Tensor:
    """OpenCV's ``(3,)``, ``(3, 1)``, ``(C, 3)`` and ``(C, 3, 1)`` vectors as ``(C, 3)``."""
    if v.shape in ((3,), (3, 1)):
        return v.reshape(1, 3)
    if v.dim() == 3 and v.shape[-1] == 1:
        v = v[..., 0]
    check_shape(v, ["C", "3"], name)
    return v


def _rows_or_one(x: torch.Tensor, num: int, name: str) -> torch.Tensor:
    """Broadcast a ``(3,)`` vector to ``(num, 3)``, or check that ``x`` already is ``(num, 3)``."""
    if x.dim() == 1:
        check_shape(x, ["3"], name)
        return x.expand(num, 3)
    check_shape(x, [str(num), "3"], name)
    return x


class Cameras:
    r"""A batch of ``C`` calibrated pinhole cameras sharing one image size.

    Convention (OpenCV): a world point :math:`X` (mm) has camera coordinates :math:`x = R X + t` and
    homogeneous pixel coordinates :math:`K x`. The camera looks along its :math:`+z`, :math:`u` grows
    to the right and :math:`v` down, and pixel (row ``i``, column ``j``) has its centre at
    ``(u, v) = (j, i)``, so the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.

    Args:
        K: intrinsics ``(C, 3, 3)`` with last row ``[0, 0, 1]``.
        R: world-to-camera rotations ``(C, 3, 3)``.
        t: world-to-camera translations ``(C, 3)`` in mm.
        image_size: ``(H, W)`` in pixels, common to all cameras.
        names: ``C`` unique names, default ``["cam0", "cam1", ...]``.
        dist: optional OpenCV distortion coefficients ``(C, k)``, ``k`` in 4, 5, 8, 12, 14. Only
            stored and saved: :meth:`project_points` ignores it (images are undistorted upstream).
        frame_offsets: optional ``C`` non-negative integers, default all 0: camera ``c``'s frame ``f``
            of the (synchronised) sequence is its own recorded frame ``f + frame_offsets[c]``, for
            streams whose recordings started at different times. Only stored and saved, as
            ``"frame_offset"`` in the camera file; the video input applies it.

    Tensors keep their floating dtype (promoted to a common one) and device; array-likes become
    float64. ``K``, ``R`` and ``t`` may require grad: :meth:`project_points` is differentiable in them.

    Raises:
        TorchconicError: on bad shapes (:class:`~torchconic.check.ShapeError`), non-finite values, a bad
            last row of ``K``, a non-rotation ``R``, a bad image size, bad names or bad frame offsets.
    """

    def __init__(self, K, R, t, image_size, names: Sequence[str] | None = None, dist=None,
                 frame_offsets: Sequence[int] | None = None) -> None:
        K, R, t, dist = _as_float_tensors(K, R, t, dist)
        num = check_shape(K, ["C", "3", "3"], "K")["C"]
        check_shape(R, [str(num), "3", "3"], "R")
        check_shape(t, [str(num), "3"], "t")
        if num == 0:
            raise TorchconicError("Cameras: expected at least one camera")
        if not all(bool(torch.isfinite(x).all()) for x in (K, R, t)):
            raise TorchconicError("Cameras: K, R and t must be finite")
        bottom = torch.tensor([0.0, 0.0, 1.0], dtype=K.dtype, device=K.device)
        if (i := _first((K[:, 2, :] != bottom).any(dim=-1))) is not None:
            raise TorchconicError(f"K[{i}]: last row must be [0, 0, 1], got {K[i, 2].tolist()}")
        error, tol = _rotation_error(R), _rotation_tolerance(R.dtype)
        if (i := _first(error > tol)) is not None:
            raise TorchconicError(f"R[{i}]: not a rotation (error {error[i].item():.2e} > {tol:.0e})")
        if dist is not None:
            k = check_shape(dist, [str(num), "k"], "dist")["k"]
            if k not in _DIST_LENGTHS:
                raise TorchconicError(f"dist: expected (C, k) with k in {_DIST_LENGTHS}, got {list(dist.shape)}")
        names = [f"cam{i}" for i in range(num)] if names is None else names
        names = [names] if isinstance(names, str) else list(names)
        if not all(isinstance(n, str) for n in names):
            raise TorchconicError(f"names: expected a list of {num} strings, got {names!r}")
        if len(names) != num or len(set(names)) != num:
            raise TorchconicError(f"names: expected {num} unique names, got {names}")
        self.K, self.R, self.t, self.dist = K, R, t, dist
        self.names: list[str] = names
        self.frame_offsets: list[int] = _frame_offsets(frame_offsets, num)
        self._image_size = _image_size(image_size)

    # ------------------------------------------------------------------ basic properties
    @property
    def image_size(self) -> tuple[int, int]:
        """``(H, W)`` in pixels."""
        return self._image_size

    @property
    def height(self) -> int:
        return self._image_size[0]

    @property
    def width(self) -> int:
        return self._image_size[1]

    @property
    def num_cameras(self) -> int:
        return self.K.shape[0]

    def __len__(self) -> int:
        return self.num_cameras

    @property
    def device(self) -> torch.device:
        return self.K.device

    @property
    def dtype(self) -> torch.dtype:
        return self.K.dtype

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Cameras:
        """Return a new ``Cameras`` with all tensors on ``device`` and cast to the floating ``dtype``;
        as with tensors, ``cameras.to(torch.float64)`` names the dtype alone."""
        if isinstance(device, torch.dtype):
            if dtype is not None:
                raise TorchconicError(f"to: two dtypes given, {device} and {dtype}")
            device, dtype = None, device
        if dtype is not None and not dtype.is_floating_point:
            raise TorchconicError(f"to: expected a floating dtype, got {dtype}")
        K, R, t, dist = (None if x is None else x.to(device=device, dtype=dtype)
                         for x in (self.K, self.R, self.t, self.dist))
        return Cameras(K, R, t, self._image_size, self.names, dist, self.frame_offsets)

    def __getitem__(self, index: int | slice | list[int] | torch.Tensor) -> Cameras:
        """Subset of the cameras; an ``int`` gives a set of one camera (shapes stay ``(1, 3, 3)`` ...)."""
        keep = torch.arange(self.num_cameras)[index].reshape(-1).tolist()
        dist = None if self.dist is None else self.dist[keep]
        return Cameras(self.K[keep], self.R[keep], self.t[keep], self._image_size,
                       [self.names[i] for i in keep], dist, [self.frame_offsets[i] for i in keep])

    def downsampled(self, factor: int = 2) -> Cameras:
        """The same cameras at ``1/factor`` resolution (one image pyramid level).

        Coarse pixel ``(i, j)`` covers fine pixels ``factor*i .. factor*i + factor - 1``, so with
        pixel centres at integers ``u' = (u + 0.5) / factor - 0.5``.

        Raises:
            TorchconicError: if the image size is not divisible by ``factor``.
        """
        H, W = self._image_size
        if factor < 1 or H % factor or W % factor:
            raise TorchconicError(f"downsampled: image size {W}x{H} is not divisible by {factor}")
        return self._rescaled(1.0 / factor, (H // factor, W // factor))

    def upsampled(self, factor: int) -> Cameras:
        """The same cameras with images ``factor`` times larger: ``u' = (u + 0.5) * factor - 0.5``."""
        if factor < 1:
            raise TorchconicError(f"upsampled: factor must be >= 1, got {factor}")
        H, W = self._image_size
        return self._rescaled(float(factor), (H * factor, W * factor))

    def _rescaled(self, scale: float, image_size: tuple[int, int]) -> Cameras:
        """Pixel grid scaled by ``scale`` about the image corner, pixel centres kept consistent."""
        shift = 0.5 * scale - 0.5
        S = torch.tensor([[scale, 0, shift], [0, scale, shift], [0, 0, 1]], dtype=self.K.dtype, device=self.K.device)
        return Cameras(S @ self.K, self.R, self.t, image_size, self.names, self.dist, self.frame_offsets)

    def __repr__(self) -> str:
        return (f"Cameras(num_cameras={self.num_cameras}, image_size={self._image_size}, names={self.names}, "
                f"dist={self.dist is not None}, dtype={self.dtype}, device={self.device})")

    # ------------------------------------------------------------------ geometry
    def projection_matrices(self) -> torch.Tensor:
        """Return ``K [R | t]`` of shape ``(C, 3, 4)``."""
        return self.K @ torch.cat([self.R, self.t[:, :, None]], dim=-1)

    def centers(self) -> torch.Tensor:
        """Return the camera centres ``-R^T t`` in world coordinates, ``(C, 3)``."""
        return -torch.einsum("cji,cj->ci", self.R, self.t)

    def project_points(self, points: torch.Tensor) -> torch.Tensor:
        """Project world points into every camera.

        Args:
            points: world points ``(*, 3)`` in mm; array-likes and other dtypes are cast to ``self.dtype``.

        Returns:
            pixel coordinates ``(u, v)`` of shape ``(*, C, 2)``. Points with camera depth ``z <= 0`` give
            meaningless (or infinite) values: callers that care test the depth themselves.
        """
        points = torch.as_tensor(points, dtype=self.dtype, device=self.device)
        check_shape(points, ["*", "3"], "points")
        P = self.projection_matrices()
        hom = torch.einsum("cij,...j->...ci", P[:, :, :3], points) + P[:, :, 3]
        return hom[..., :2] / hom[..., 2:]

    # ------------------------------------------------------------------ JSON files
    def save(self, path: str | os.PathLike) -> None:
        """Write the cameras as indented JSON (mm, OpenCV convention), creating parent directories.

        Format: ``{"cameras": [{"name", "K": 3x3, "R": 3x3, "t": [3], "width", "height"[, "dist": [k]]
        [, "frame_offset": int]}]}``; ``frame_offset`` is written only when some camera's is not 0.
        Floats are written with ``repr`` precision, so :meth:`load` gives back the same (float64) values.
        """
        K, R, t = (x.detach().cpu().double().tolist() for x in (self.K, self.R, self.t))
        dist = None if self.dist is None else self.dist.detach().cpu().double().tolist()
        cameras = []
        for i, name in enumerate(self.names):
            cam = {"name": name, "K": K[i], "R": R[i], "t": t[i], "width": self.width, "height": self.height}
            if dist is not None:
                cam["dist"] = dist[i]
            if any(self.frame_offsets):
                cam["frame_offset"] = self.frame_offsets[i]
            cameras.append(cam)
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w", encoding="utf-8") as f:
            json.dump({"cameras": cameras}, f, indent=2, allow_nan=False)
            f.write("\n")

    @classmethod
    def load(cls, path: str | os.PathLike) -> Cameras:
        """Read a camera file written by :meth:`save` (or by hand) into float64 tensors.

        Distortion vectors of different lengths are zero-padded to the longest, which OpenCV reads
        as the same models; ``dist`` must be given for all cameras or none. ``frame_offset`` (a
        non-negative integer) is optional per camera, 0 where missing.

        Raises:
            CameraFileError: one line ``"<path>: <field>: <problem>"``.
        """
        name = os.fspath(path)
        data = read_json(name, CameraFileError)
        try:
            return _parse_cameras(data)
        except TorchconicError as e:  # the constructor's messages are one line too
            raise CameraFileError(f"{name}: {e}") from None

    # ------------------------------------------------------------------ conversions
    def to_kornia(self) -> "PinholeCamera":
        """Return a kornia ``PinholeCamera`` with intrinsics/extrinsics ``(C, 4, 4)`` and height/width ``(C,)``."""
        from kornia.geometry.camera import PinholeCamera

        eye4 = torch.eye(4, dtype=self.dtype, device=self.device).repeat(self.num_cameras, 1, 1)
        intrinsics, extrinsics = eye4.clone(), eye4.clone()
        intrinsics[:, :3, :3] = self.K
        extrinsics[:, :3, :3] = self.R
        extrinsics[:, :3, 3] = self.t
        size = torch.ones(self.num_cameras, dtype=self.dtype, device=self.device)
        return PinholeCamera(intrinsics, extrinsics, size * self.height, size * self.width)

    @classmethod
    def from_kornia(cls, cam: "PinholeCamera", names: Sequence[str] | None = None) -> Cameras:
        """Build cameras from a kornia ``PinholeCamera`` whose cameras all have the same integer size."""
        sizes = torch.stack([cam.height, cam.width], dim=-1).reshape(-1, 2)
        if not (sizes == sizes[0]).all() or not (sizes == sizes.round()).all():
            raise TorchconicError(f"from_kornia: expected one integer image size, got {sizes.tolist()}")
        intrinsics, extrinsics = cam.intrinsics, cam.extrinsics
        return cls(intrinsics[:, :3, :3], extrinsics[:, :3, :3], extrinsics[:, :3, 3],
                   tuple(int(s) for s in sizes[0].tolist()), names)

    @classmethod
    def from_opencv(cls, camera_matrix, rvec, tvec, image_size, dist=None,
                    names: Sequence[str] | None = None) -> Cameras:
        """Build cameras from OpenCV calibration results (``cv2.calibrateCamera``, ``cv2.solvePnP``).

        Args:
            camera_matrix: ``(C, 3, 3)``, or ``(3, 3)`` shared by all cameras.
            rvec: Rodrigues rotation vectors ``(C, 3)`` or ``(C, 3, 1)``, or one ``(3,)`` / ``(3, 1)``.
            tvec: translations in mm, same shapes as ``rvec``.
            image_size: ``(H, W)`` -- note: OpenCV's ``imageSize`` arguments are ``(W, H)``.
            dist: ``(C, k)``, or ``(k,)`` / ``(1, k)`` shared by all cameras.
            names: as in :class:`Cameras`.
        """
        from kornia.geometry.conversions import axis_angle_to_rotation_matrix

        camera_matrix, rvec, tvec, dist = _as_float_tensors(camera_matrix, rvec, tvec, dist)
        rvec, tvec = _opencv_vectors(rvec, "rvec"), _opencv_vectors(tvec, "tvec")
        num = rvec.shape[0]
        check_shape(tvec, [str(num), "3"], "tvec")
        K = camera_matrix.repeat(num, 1, 1) if camera_matrix.dim() == 2 else camera_matrix
        if dist is not None and (dist.dim() == 1 or dist.shape[0] == 1):
            dist = dist.reshape(1, -1).repeat(num, 1)
        return cls(K, axis_angle_to_rotation_matrix(rvec), tvec, image_size, names, dist)

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 0.0, 1.0), image_size=(240, 320), fov_deg: float = 50.0,
                names: Sequence[str] | None = None) -> Cameras:
        """Cameras at ``eye`` looking at ``target``, the image's up direction (``-v``) as close to ``up`` as possible.

        The principal point is the image centre ``((W - 1) / 2, (H - 1) / 2)``, pixels are square and the
        focal length is ``f = (W / 2) / tan(fov_deg / 2)`` (``fov_deg`` is the horizontal field of view).

        Args:
            eye: camera centres ``(C, 3)`` in mm.
            target: ``(3,)`` or ``(C, 3)``.
            up: ``(3,)`` or ``(C, 3)``.

        Raises:
            TorchconicError: when ``eye == target`` or ``up`` is parallel to the viewing direction.
        """
        eye, target, up = _as_float_tensors(eye, target, up)
        num = check_shape(eye, ["C", "3"], "eye")["C"]
        target, up = _rows_or_one(target, num, "target"), _rows_or_one(up, num, "up")
        if not 0.0 < fov_deg < 180.0:
            raise TorchconicError(f"look_at: fov_deg must be in (0, 180), got {fov_deg}")
        view = target - eye
        scale = torch.maximum(eye.norm(dim=-1), target.norm(dim=-1)).clamp_min(1.0)
        if (i := _first(view.norm(dim=-1) <= 10 * torch.finfo(eye.dtype).eps * scale)) is not None:
            raise TorchconicError(f"look_at: eye[{i}] equals its target")
        z = _unit(view)
        # x = z cross up points right of the view when -v is up; it vanishes when up is parallel to z.
        right = torch.linalg.cross(z, _unit(up))
        if (i := _first(right.norm(dim=-1) < 1e-6)) is not None:
            raise TorchconicError(f"look_at: up[{i}] is parallel to the viewing direction")
        x = _unit(right)
        R = torch.stack([x, torch.linalg.cross(z, x), z], dim=-2)
        height, width = _image_size(image_size)
        f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
        K = torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]],
                         dtype=eye.dtype, device=eye.device).repeat(num, 1, 1)
        return cls(K, R, -(R @ eye[:, :, None])[:, :, 0], (height, width), names)

    @classmethod
    def around(cls, target=(0.0, 0.0, 0.0), distance: float = 500.0, num_cameras: int = 3,
               image_size=(240, 320), fov_deg: float = 50.0, elevation_deg: float = 20.0,
               up=(0.0, 0.0, 1.0), start_deg: float = 0.0) -> Cameras:
        """``num_cameras`` cameras on a circle around ``target``, all looking at it (see :meth:`look_at`).

        Camera ``k`` sits at ``distance`` mm from ``target``, at azimuth ``start_deg + k * 360 / num_cameras``
        about ``up`` and raised by ``elevation_deg`` towards ``up``. Azimuth 0 is the direction of world
        ``+x`` (or ``+y`` when ``up`` is along ``x``) made perpendicular to ``up``.
        """
        target, up = _as_float_tensors(target, up)
        check_shape(target, ["3"], "target")
        check_shape(up, ["3"], "up")
        if num_cameras < 1 or distance <= 0:
            raise TorchconicError(f"around: need num_cameras >= 1 and distance > 0, got {num_cameras}, {distance}")
        up = _unit(up)
        axes = torch.eye(3, dtype=up.dtype, device=up.device)
        ref = axes[0] if abs(float(up[0])) < 0.9 else axes[1]
        e1 = _unit(ref - (ref @ up) * up)
        e2 = torch.linalg.cross(up, e1)
        azimuth = torch.deg2rad(start_deg + torch.arange(num_cameras, dtype=up.dtype, device=up.device)
                                * (360.0 / num_cameras))
        elevation = math.radians(elevation_deg)
        direction = math.cos(elevation) * (torch.cos(azimuth)[:, None] * e1 + torch.sin(azimuth)[:, None] * e2)
        eye = target + distance * (direction + math.sin(elevation) * up)
        return cls.look_at(eye, target, up, image_size, fov_deg)


def _parse_cameras(data: Any) -> Cameras:
    """Check the JSON structure field by field, so that errors name the field; raises TorchconicError."""
    cameras = data.get("cameras") if isinstance(data, dict) else None
    if not isinstance(cameras, list) or not cameras:
        raise TorchconicError('cameras: expected a non-empty "cameras" list')
    fields: dict[str, list] = {"name": [], "K": [], "R": [], "t": [], "dist": [], "frame_offset": []}
    size = None
    for i, cam in enumerate(cameras):
        where = f"cameras[{i}]"
        if not isinstance(cam, dict):
            raise TorchconicError(f"{where}: expected an object")
        for key in ("name", "K", "R", "t", "width", "height"):
            if key not in cam:
                raise TorchconicError(f"{where}.{key}: missing")
        if not isinstance(cam["name"], str):
            raise TorchconicError(f"{where}.name: expected a string")
        if cam["name"] in fields["name"]:
            raise TorchconicError(f"{where}.name: duplicate name {cam['name']!r}")
        for j, key in enumerate(("height", "width")):
            if type(cam[key]) is not int or cam[key] <= 0:
                raise TorchconicError(f"{where}.{key}: expected a positive integer, got {cam[key]!r}")
            if size is not None and cam[key] != size[j]:
                raise TorchconicError(f"{where}.{key}: {cam[key]} differs from cameras[0].{key} {size[j]} "
                                 "(one image size per camera file)")
        size = (cam["height"], cam["width"])
        K, R, t = (numbers(cam[key], shape, f"{where}.{key}", TorchconicError)
                   for key, shape in (("K", (3, 3)), ("R", (3, 3)), ("t", (3,))))
        if K[2].tolist() != [0.0, 0.0, 1.0]:
            raise TorchconicError(f"{where}.K: last row must be [0, 0, 1], got {K[2].tolist()}")
        error = _rotation_error(R).item()
        if not error <= _rotation_tolerance(R.dtype):
            raise TorchconicError(f"{where}.R: not a rotation (error {error:.2e})")
        if ("dist" in cam) != ("dist" in cameras[0]):
            raise TorchconicError(f"{where}.dist: give dist for all cameras or none")
        if "dist" in cam:
            dist = cam["dist"]
            if not isinstance(dist, list) or len(dist) not in _DIST_LENGTHS:
                raise TorchconicError(f"{where}.dist: expected a list of 4, 5, 8, 12 or 14 numbers")
            fields["dist"].append(numbers(dist, (len(dist),), f"{where}.dist", TorchconicError))
        offset = cam.get("frame_offset", 0)
        if type(offset) is not int or offset < 0:
            raise TorchconicError(f"{where}.frame_offset: expected a non-negative integer, got {offset!r}")
        fields["frame_offset"].append(offset)
        for key, value in (("name", cam["name"]), ("K", K), ("R", R), ("t", t)):
            fields[key].append(value)
    dist = None
    if fields["dist"]:
        k = max(len(d) for d in fields["dist"])
        dist = torch.stack([torch.nn.functional.pad(d, (0, k - len(d))) for d in fields["dist"]])
    return Cameras(torch.stack(fields["K"]), torch.stack(fields["R"]), torch.stack(fields["t"]),
                   size, fields["name"], dist, fields["frame_offset"])


def demo_cameras(num_cameras: int, image_size: tuple[int, int], distance: float = 450.0,
                 target=(0.0, 0.0, 0.0)) -> Cameras:
    """Cameras evenly around the default hand's long axis (y), slightly raised, palm view first.

    The rig of the synthetic sequences, the benchmark and the tests (:meth:`Cameras.around` with
    ``up = +y``, azimuth 90 degrees first and 10 degrees of elevation).
    """
    return Cameras.around(target=target, distance=distance, num_cameras=num_cameras, image_size=image_size,
                          up=(0.0, 1.0, 0.0), start_deg=90.0, elevation_deg=10.0)
