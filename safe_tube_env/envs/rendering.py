"""Rendering: highway-env's road drawing plus our own overlay layer.

Colours follow the paper's figures: perceived ego in purple, true ego in blue, other cars in red,
IRIS regions in green; the shield adds tube cross-sections, nominal and Frenet plans and the
predicted occupancy boxes through :class:`Overlay`.

The world is drawn by highway-env with its y axis pointing down; we flip the finished frame so that
the picture is in the usual mathematical orientation (y up, left turns turn left).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = ["COLORS", "Overlay", "Renderer"]

COLORS: dict[str, tuple[int, int, int]] = {
    "true_ego": (40, 90, 230),
    "perceived_ego": (150, 40, 200),
    "car": (220, 40, 40),
    "iris": (40, 190, 70),
    "tube": (250, 200, 40),
    "nominal": (255, 255, 255),
    "frenet": (0, 220, 220),
    "occupancy": (255, 140, 0),
}


@dataclass
class Overlay:
    """Extra shapes drawn over the scene for one frame (world coordinates, m).

    Each entry is ``(vertices (k, 2), colour name or RGB, line width)``; width 0 fills.
    """

    polygons: list[tuple[FloatArray, str | tuple[int, int, int], int]] = field(default_factory=list)
    polylines: list[tuple[FloatArray, str | tuple[int, int, int], int]] = field(
        default_factory=list
    )

    def clear(self) -> None:
        """Remove every shape."""
        self.polygons.clear()
        self.polylines.clear()


def _rgb(c: str | tuple[int, int, int]) -> tuple[int, int, int]:
    return COLORS[c] if isinstance(c, str) else c


class Renderer:
    """Draws one scene with pygame, offscreen (``rgb_array``) or in a window (``human``).

    Parameters
    ----------
    mode : {"rgb_array", "human"}
    width, height : int
        Frame size, px.
    scaling : float
        Pixels per metre.
    """

    def __init__(
        self, mode: str, width: int = 900, height: int = 450, scaling: float = 5.0
    ) -> None:
        import pygame
        from highway_env.road.graphics import WorldSurface

        self._pg = pygame
        self.mode = mode
        self.size = (width, height)
        if mode == "human":
            if os.environ.get("SDL_VIDEODRIVER") == "dummy":
                raise RuntimeError("render_mode='human' needs a display; SDL_VIDEODRIVER=dummy")
            pygame.display.init()
            pygame.display.set_caption("SafeTube")
            self.screen = pygame.display.set_mode(self.size)
        self.surface = WorldSurface(self.size, 0, pygame.Surface(self.size))
        self.surface.scaling = scaling
        self.surface.centering_position = (0.35, 0.5)

    def draw(
        self,
        hw_road: object,
        center: FloatArray,
        cars: list[FloatArray],
        true_ego: FloatArray,
        perceived_ego: FloatArray,
        overlay: Overlay,
    ) -> NDArray[np.uint8] | None:
        """Draw a frame.

        Parameters
        ----------
        hw_road : highway_env.road.road.Road
            The road network to draw.
        center : ndarray, shape (2,)
            World point at the view's anchor, m.
        cars, true_ego, perceived_ego : ndarray, shape (4, 2)
            Footprint corners, m.
        overlay : Overlay

        Returns
        -------
        ndarray of uint8, shape (height, width, 3) or None
            The frame for ``rgb_array``; ``None`` in ``human`` mode.
        """
        from highway_env.road.graphics import RoadGraphics

        pg = self._pg
        surf = self.surface
        surf.move_display_window_to(np.asarray(center, dtype=float))
        RoadGraphics.display(hw_road, surf)

        def pix(v: FloatArray) -> list[tuple[int, int]]:
            return [surf.pos2pix(float(p[0]), float(p[1])) for p in v]

        layer = pg.Surface(self.size, pg.SRCALPHA)
        for verts, color, width in overlay.polygons:
            if len(verts) >= 3:
                rgb = _rgb(color)
                if width == 0:
                    pg.draw.polygon(layer, (*rgb, 70), pix(verts), 0)
                    pg.draw.polygon(layer, (*rgb, 200), pix(verts), 1)
                else:
                    pg.draw.polygon(layer, (*rgb, 220), pix(verts), width)
        for verts, color, width in overlay.polylines:
            if len(verts) >= 2:
                pg.draw.lines(layer, (*_rgb(color), 255), False, pix(verts), max(1, width))
        surf.blit(layer, (0, 0))
        for c in cars:
            pg.draw.polygon(surf, COLORS["car"], pix(c), 0)
        pg.draw.polygon(surf, COLORS["true_ego"], pix(true_ego), 0)
        pg.draw.polygon(surf, COLORS["perceived_ego"], pix(perceived_ego), 2)

        flipped = pg.transform.flip(surf, False, True)
        if self.mode == "human":
            self.screen.blit(flipped, (0, 0))
            pg.event.pump()
            pg.display.flip()
            return None
        frame = pg.surfarray.array3d(flipped)
        return np.ascontiguousarray(np.transpose(frame, (1, 0, 2)))

    def close(self) -> None:
        """Close the window (human mode)."""
        if self.mode == "human":
            self._pg.display.quit()
