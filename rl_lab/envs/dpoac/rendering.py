"""Drawing DPOAC with pygame (Gymnasium's classic-control renderer, as CartPole's)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium.error import DependencyNotInstalled

from rl_lab.config import DPOACConfig

_SCREEN_W, _SCREEN_H = 600, 400
SCREEN_SIZE = (_SCREEN_W, _SCREEN_H)


def draw(pygame: Any, gfxdraw: Any, state: np.ndarray, force: float, settings: DPOACConfig) -> Any:
    """One frame (a pygame Surface): track, cart, both rods, force arrow."""
    p = settings
    world_w = 2.0 * p.x_threshold * 1.2  # track plus a margin either side
    track_y = 110.0  # pixel height of the cart's hinge (y grows upwards until the flip)
    scale = min(_SCREEN_W / world_w, (_SCREEN_H - track_y - 20.0) / (p.L1 + p.L2))
    surf = pygame.Surface((_SCREEN_W, _SCREEN_H))
    surf.fill((255, 255, 255))

    x, th1, th2 = float(state[0]), float(state[1]), float(state[2])
    cx = _SCREEN_W / 2.0 + x * scale
    # track and its limits
    gfxdraw.hline(surf, 0, _SCREEN_W, int(track_y - 18), (0, 0, 0))
    for edge in (-p.x_threshold, p.x_threshold):
        ex = int(_SCREEN_W / 2.0 + edge * scale)
        gfxdraw.vline(surf, ex, int(track_y - 28), int(track_y - 8), (200, 0, 0))
    # cart
    cw, ch = 50.0, 30.0
    cart = [(cx - cw / 2, track_y - 15), (cx - cw / 2, track_y + ch - 15), (cx + cw / 2, track_y + ch - 15),
            (cx + cw / 2, track_y - 15)]
    gfxdraw.filled_polygon(surf, cart, (40, 40, 40))
    gfxdraw.aapolygon(surf, cart, (0, 0, 0))

    def rod(x0: float, y0: float, theta: float, length: float, colour: tuple[int, int, int]) -> tuple[float, float]:
        # theta from upright, positive towards +x: tip = base + L (sin, cos)
        x1, y1 = x0 + length * scale * math.sin(theta), y0 + length * scale * math.cos(theta)
        half = 4.0
        nx, ny = half * math.cos(theta), -half * math.sin(theta)
        poly = [(x0 - nx, y0 - ny), (x1 - nx, y1 - ny), (x1 + nx, y1 + ny), (x0 + nx, y0 + ny)]
        gfxdraw.filled_polygon(surf, poly, colour)
        gfxdraw.aapolygon(surf, poly, colour)
        return x1, y1

    jx, jy = rod(cx, track_y, th1, p.L1, (202, 152, 101))
    rod(jx, jy, th2, p.L2, (101, 152, 202))
    for hx, hy in ((cx, track_y), (jx, jy)):
        gfxdraw.filled_circle(surf, int(hx), int(hy), 5, (129, 132, 203))
        gfxdraw.aacircle(surf, int(hx), int(hy), 5, (129, 132, 203))
    # force arrow below the cart, length proportional to u / force_max
    if force != 0.0:
        ay = int(track_y - 35)
        length = 60.0 * force / p.force_max
        tip = cx + length
        gfxdraw.hline(surf, int(min(cx, tip)), int(max(cx, tip)), ay, (0, 150, 0))
        head = 8.0 if length > 0 else -8.0
        gfxdraw.filled_trigon(surf, int(tip), ay, int(tip - head), ay + 5, int(tip - head), ay - 5, (0, 150, 0))
    return pygame.transform.flip(surf, False, True)


def import_pygame() -> tuple[Any, Any]:
    try:
        import pygame
        from pygame import gfxdraw
    except ImportError as e:
        raise DependencyNotInstalled(
            'pygame is not installed; rendering DPOAC needs it: run `pip install "gymnasium[classic_control]"` '
            "(or `pip install pygame`)"
        ) from e
    return pygame, gfxdraw


def frame(pygame: Any, surf: Any) -> np.ndarray:
    return np.transpose(np.array(pygame.surfarray.pixels3d(surf)), axes=(1, 0, 2))

