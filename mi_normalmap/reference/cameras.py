"""Mitsuba's ``perspective`` and ``orthographic`` sensors in float64: the ray through a film
position, and ``look_at``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Union

import numpy as np

from .._util import check_integer
from ._checks import _affine, _vector


def look_at(origin, target, up) -> np.ndarray:
    """Camera-to-world matrix (4, 4), built exactly as Mitsuba's ``Transform4f.look_at``.

    Columns: ``left = normalize(cross(up, dir))``, ``new_up = cross(dir, left)``,
    ``dir = normalize(target - origin)``, ``origin``. Camera space is therefore
    (x = left, y = up, z = forward).

    Raises:
        ValueError: ``origin == target`` or ``up`` parallel to the viewing direction.
    """
    origin = _vector("look_at", "origin", origin)
    target = _vector("look_at", "target", target)
    up = _vector("look_at", "up", up)
    direction = target - origin
    if np.linalg.norm(direction) == 0:
        raise ValueError(f"look_at: origin and target are the same point {origin.tolist()}")
    direction = direction / np.linalg.norm(direction)
    left = np.cross(up, direction)
    if np.linalg.norm(left) < 1e-12:
        raise ValueError(f"look_at: up={up.tolist()} is parallel to the viewing direction "
                         f"{direction.tolist()}; accepted: any other up vector")
    left = left / np.linalg.norm(left)
    new_up = np.cross(direction, left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, new_up, direction, origin
    return m


def _film_size(owner: str, width, height) -> None:
    for name, v in (("width", width), ("height", height)):
        check_integer(owner, name, v, low=1)


def _clip_range(owner: str, near_clip, far_clip) -> None:
    if not (math.isfinite(near_clip) and math.isfinite(far_clip) and 0 < near_clip < far_clip):
        raise ValueError(f"{owner}: near_clip={near_clip!r}, far_clip={far_clip!r} are invalid; "
                         "accepted: 0 < near_clip < far_clip, finite")


class _Camera:
    """What Mitsuba's sensors share: ``to_world``, the film size and the clip range, checked
    once for both camera dataclasses (messages name the concrete class)."""

    def _check_common(self) -> None:
        owner = type(self).__name__
        object.__setattr__(self, "to_world", _affine(owner, "to_world", self.to_world))
        _film_size(owner, self.width, self.height)
        _clip_range(owner, self.near_clip, self.far_clip)


@dataclass(frozen=True, eq=False)
class PerspectiveCamera(_Camera):
    """Mitsuba's ``perspective`` sensor with ``fov_axis="x"`` and no principal point offset.

    Attributes:
        to_world: (4, 4) camera-to-world (usually :func:`look_at`); camera space is
            (x = left, y = up, z = forward).
        width, height: film resolution in pixels.
        fov: horizontal field of view in degrees, in (0, 180).
        near_clip, far_clip: ray segment along the camera's z axis (Mitsuba's defaults).
    """

    to_world: np.ndarray
    width: int
    height: int
    fov: float
    near_clip: float = 1e-2
    far_clip: float = 1e4

    def __post_init__(self):
        self._check_common()
        if not (isinstance(self.fov, (int, float)) and 0 < self.fov < 180):
            raise ValueError(f"PerspectiveCamera: fov={self.fov!r} is invalid; "
                             "accepted: degrees in (0, 180)")

    def sample_rays(self, position) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-space rays through film positions, as ``Sensor.sample_ray`` makes them.

        Args:
            position: (..., 2) film position in [0, 1]^2, x right, y down.

        Returns:
            ``(o, d, maxt)``: origins on the near plane (..., 3), unit directions (..., 3)
            and the segment length (...,) up to the far plane.
        """
        position = np.asarray(position, dtype=np.float64)
        tan_half = math.tan(math.radians(0.5 * self.fov))
        aspect = self.width / self.height
        local = np.stack([(1.0 - 2.0 * position[..., 0]) * tan_half,
                          (1.0 - 2.0 * position[..., 1]) * tan_half / aspect,
                          np.ones(position.shape[:-1])], axis=-1)
        local /= np.linalg.norm(local, axis=-1, keepdims=True)
        d = local @ self.to_world[:3, :3].T
        near_t = self.near_clip / local[..., 2]
        o = self.to_world[:3, 3] + d * near_t[..., None]
        maxt = self.far_clip / local[..., 2] - near_t
        return o, d, maxt


@dataclass(frozen=True, eq=False)
class OrthographicCamera(_Camera):
    """Mitsuba's ``orthographic`` sensor.

    Attributes:
        to_world: (4, 4) camera-to-world; the film spans camera-space x in [-1, 1] and
            y in [-1/aspect, 1/aspect], so a scale in ``to_world`` sets the viewed extent
            (e.g. ``look_at(...) @ diag(s, s, 1, 1)``).
        width, height: film resolution in pixels.
        near_clip, far_clip: ray segment along the camera's z axis (Mitsuba's defaults).
    """

    to_world: np.ndarray
    width: int
    height: int
    near_clip: float = 1e-2
    far_clip: float = 1e4

    def __post_init__(self):
        self._check_common()

    def sample_rays(self, position) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-space rays through film positions; see :meth:`PerspectiveCamera.sample_rays`."""
        position = np.asarray(position, dtype=np.float64)
        aspect = self.width / self.height
        local = np.stack([1.0 - 2.0 * position[..., 0],
                          (1.0 - 2.0 * position[..., 1]) / aspect,
                          np.full(position.shape[:-1], self.near_clip)], axis=-1)
        o = local @ self.to_world[:3, :3].T + self.to_world[:3, 3]
        forward = self.to_world[:3, 2] / np.linalg.norm(self.to_world[:3, 2])
        d = np.broadcast_to(forward, o.shape)
        maxt = np.full(position.shape[:-1], self.far_clip - self.near_clip)
        return o, d, maxt


Camera = Union[PerspectiveCamera, OrthographicCamera]
