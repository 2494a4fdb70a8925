"""Convex sets (H-polytopes, zonotopes, ellipsoids) and a fast 2-D IRIS."""

from safe_tube_env.geometry.ellipsoid import Ellipsoid, maximum_volume_inscribed_ellipsoid
from safe_tube_env.geometry.hpolytope import HPolytope
from safe_tube_env.geometry.iris import IrisOptions, IrisRegion, iris
from safe_tube_env.geometry.zonotope import Zonotope

__all__ = [
    "Ellipsoid",
    "HPolytope",
    "IrisOptions",
    "IrisRegion",
    "Zonotope",
    "iris",
    "maximum_volume_inscribed_ellipsoid",
]
