"""Typed errors of the depth engine. Messages name the file, the value and what was expected."""

from __future__ import annotations


class MVSError(Exception):
    """Base class of every error the engine raises on purpose."""


class SceneError(MVSError):
    """A scene folder or archive cannot be used (missing, extra or unreadable files, bad pairs)."""


class CameraError(SceneError):
    """A camera file is malformed or physically impossible (singular K, non-orthonormal R, bad range)."""


class ConfigError(MVSError):
    """A configuration value is out of range or inconsistent."""


class CheckpointError(MVSError):
    """A checkpoint is unreadable or does not match the network it is loaded into."""


class ShapeError(MVSError, ValueError):
    """A tensor or array does not have the documented shape."""


class SfmError(SceneError):
    """Structure from motion found no usable cameras for the photos (the message names the photos to add or drop)."""
