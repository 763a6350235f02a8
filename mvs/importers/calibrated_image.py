"""A photograph with its pinhole camera, as read from a foreign format, before depth ranges exist."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mvs.errors import CameraError
from mvs.io.cams import Camera, validate_camera
from mvs.io.images import image_size


@dataclass(frozen=True)
class CalibratedImage:
    """One image and its pinhole camera.

    Attributes:
        name: the image's name in its source format (used in messages and in the id map).
        path: the image file.
        K: (3, 3) float64 intrinsics in pixels of the image at ``path``, in the engine's convention
            (:mod:`mvs.geometry`): integer coordinates are pixel centres, so the centre of the
            top-left pixel is (0, 0). Importers of formats with another convention convert.
        cam_T_world: (4, 4) float64 rigid transform, world -> camera (x_cam = R X + t).
        width: image width in pixels.
        height: image height in pixels.
    """

    name: str
    path: Path
    K: np.ndarray
    cam_T_world: np.ndarray
    width: int
    height: int

    def camera(self, depth_min: float, depth_max: float) -> Camera:
        """The MVSNet :class:`Camera` of this image with the given depth range."""
        return Camera(K=self.K, cam_T_world=self.cam_T_world, depth_min=depth_min, depth_max=depth_max)

    def validate(self, source: str) -> None:
        """Refuse a singular K or a non-rigid extrinsic (the depth range is checked later).

        Raises:
            CameraError: naming ``source`` and what is wrong.
        """
        validate_camera(self.camera(1.0, 2.0), source)


def rigid_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The (4, 4) transform x -> R x + t, i.e. [R t; 0 0 0 1], from a (3, 3) R and a (3,) t."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def check_image_size(path: Path, width: int, height: int, source: str) -> None:
    """Refuse an image whose size differs from the one its camera was calibrated for.

    Raises:
        SceneError: the image is missing or unreadable.
        CameraError: naming the image, both sizes and the camera's source.
    """
    actual = image_size(path)
    if actual != (width, height):
        raise CameraError(
            f"{path}: image is {actual[0]}x{actual[1]} but its camera ({source}) is calibrated for "
            f"{width}x{height}; use the images the calibration was computed on"
        )
