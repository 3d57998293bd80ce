"""Drawing of the flying robot with pygame, imported only when a frame is asked for."""

from __future__ import annotations

import os

import numpy as np
from gymnasium.error import DependencyNotInstalled

SCREEN = 500
WORLD = 12.0
"""Side of the drawn square of the (x1, x2) plane, in metres, centred on the origin."""
ARM = 0.6
"""Half-length of the drawn body, metres."""


class RobotRenderer:
    """Draws the robot (body, thrust direction, flames proportional to the thrusts).

    ``"rgb_array"`` draws on an off-screen surface (no display needed); ``"human"`` opens a
    window and paces frames at ``fps``.
    """

    def __init__(self, render_mode: str, fps: float):
        try:
            import pygame
        except ImportError as e:
            raise DependencyNotInstalled(
                'pygame is needed to render FlyingRobot-v0: pip install "cegil-gym[render]"'
            ) from e
        self.pygame = pygame
        self.render_mode = render_mode
        self.fps = fps
        if render_mode == "human":
            pygame.display.init()
            self.screen = pygame.display.set_mode((SCREEN, SCREEN))
            self.clock = pygame.time.Clock()
        else:
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
            self.screen = pygame.Surface((SCREEN, SCREEN))

    def _px(self, point: np.ndarray) -> tuple[int, int]:
        scale = SCREEN / WORLD
        return int(SCREEN / 2 + point[0] * scale), int(SCREEN / 2 - point[1] * scale)

    def draw(self, state: np.ndarray, thrust: np.ndarray) -> np.ndarray | None:
        """Draw one frame; returns an (H, W, 3) uint8 array in ``"rgb_array"`` mode."""
        pg = self.pygame
        surf = self.screen
        surf.fill((255, 255, 255))
        origin = self._px(np.zeros(2))
        pg.draw.circle(surf, (120, 200, 120), origin, int(SCREEN / WORLD * 0.5), width=2)
        pg.draw.line(surf, (200, 200, 200), (0, origin[1]), (SCREEN, origin[1]))
        pg.draw.line(surf, (200, 200, 200), (origin[0], 0), (origin[0], SCREEN))
        centre, theta = state[:2], state[2]
        heading = np.array([np.cos(theta), np.sin(theta)])
        across = np.array([-heading[1], heading[0]])
        ends = (centre + ARM * across, centre - ARM * across)
        pg.draw.line(surf, (40, 40, 160), self._px(ends[0]), self._px(ends[1]), width=6)
        pg.draw.line(surf, (40, 40, 40), self._px(centre), self._px(centre + 0.5 * heading), 3)
        for end, u in zip(ends, thrust, strict=True):
            flame = end - 0.3 * u * heading
            pg.draw.line(surf, (230, 120, 20), self._px(end), self._px(flame), width=4)
        if self.render_mode == "human":
            pg.event.pump()
            pg.display.flip()
            self.clock.tick(self.fps)
            return None
        return np.transpose(pg.surfarray.array3d(surf), (1, 0, 2)).copy()

    def close(self) -> None:
        if self.render_mode == "human":
            self.pygame.display.quit()
