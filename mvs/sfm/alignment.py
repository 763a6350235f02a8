"""Comparing recovered cameras with reference cameras: a similarity alignment, then per-view errors.

Structure from motion recovers cameras up to a similarity (rotation, translation, scale), so the
recovered camera centres are first mapped onto the reference centres by the least-squares
similarity of Umeyama (1991); then, per view, the rotation error is the angle of
``R_ref R_sfm'^T`` (with ``R_sfm'`` the aligned rotation) and the centre error is the distance of
the aligned centre to the reference centre, divided by the scene extent (the largest distance
between two reference centres, unless given).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvs.check import check_shape, check_shapes
from mvs.errors import CameraError


@dataclass(frozen=True)
class Similarity:
    """``x_ref = scale * rotation @ x_src + translation``.

    Attributes:
        rotation: (3, 3) proper rotation.
        translation: (3,).
        scale: > 0.
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points of the source frame in the reference frame."""
        check_shape(points, "N 3", "points")
        return self.scale * points @ self.rotation.T + self.translation


def camera_centres(cams_T_world: np.ndarray) -> np.ndarray:
    """(V, 3) world positions of the cameras of (V, 4, 4) world -> camera transforms."""
    check_shape(cams_T_world, "V 4 4", "cams_T_world")
    R, t = cams_T_world[:, :3, :3], cams_T_world[:, :3, 3]
    return -np.einsum("vji,vj->vi", R, t)


def umeyama(src: np.ndarray, ref: np.ndarray) -> Similarity:
    """The similarity minimising ``sum |ref_i - (s R src_i + t)|^2`` over (N, 3) matched points.

    Raises:
        CameraError: fewer than 3 points, or all of them (nearly) on one line.
    """
    check_shapes([(src, "N 3", "src"), (ref, "N 3", "ref")])
    if len(src) < 3:
        raise CameraError(f"a similarity alignment needs at least 3 camera centres, got {len(src)}")
    mu_s, mu_r = src.mean(0), ref.mean(0)
    xs, xr = src - mu_s, ref - mu_r
    var_s = float((xs**2).sum() / len(src))
    cov = xr.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    if var_s < 1e-18 or D[1] < 1e-9 * max(D[0], 1e-18):
        raise CameraError("the camera centres are (nearly) collinear or coincident; no unique similarity aligns them")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / var_s)
    return Similarity(rotation=R, translation=mu_r - scale * R @ mu_s, scale=scale)


@dataclass(frozen=True)
class PoseErrors:
    """Per-view errors after alignment.

    Attributes:
        rotation_deg: (V,) rotation error in degrees.
        centre: (V,) centre error in the reference's units.
        extent: the scene extent the relative errors divide by.
        similarity: the alignment used.
    """

    rotation_deg: np.ndarray
    centre: np.ndarray
    extent: float
    similarity: Similarity

    @property
    def centre_relative(self) -> np.ndarray:
        """(V,) centre error as a fraction of :attr:`extent`."""
        return self.centre / self.extent


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle in degrees of a (3, 3) rotation (0 for the identity)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def pose_errors(sfm_T_world: np.ndarray, ref_T_world: np.ndarray, extent: float | None = None) -> PoseErrors:
    """Align recovered cameras to reference ones by their centres and measure each view's error.

    Args:
        sfm_T_world: (V, 4, 4) recovered world -> camera transforms (any similarity frame).
        ref_T_world: (V, 4, 4) reference world -> camera transforms, same views in the same order.
        extent: the scene size for relative errors (default: the largest distance between two
            reference camera centres).

    Raises:
        CameraError: fewer than 3 views or collinear centres (see :func:`umeyama`).
    """
    check_shapes([(sfm_T_world, "V 4 4", "sfm_T_world"), (ref_T_world, "V 4 4", "ref_T_world")])
    c_sfm, c_ref = camera_centres(sfm_T_world), camera_centres(ref_T_world)
    sim = umeyama(c_sfm, c_ref)
    if extent is None:
        extent = float(np.max(np.linalg.norm(c_ref[:, None] - c_ref[None], axis=-1)))
    # A world point x_ref = s R x_sfm + t, so the aligned world -> camera rotation is R_sfm R^T.
    rot = np.array(
        [
            rotation_angle_deg(r[:3, :3] @ (s[:3, :3] @ sim.rotation.T).T)
            for s, r in zip(sfm_T_world, ref_T_world, strict=True)
        ]
    )
    centre = np.linalg.norm(sim.apply(c_sfm) - c_ref, axis=1)
    return PoseErrors(rotation_deg=rot, centre=centre, extent=extent, similarity=sim)
