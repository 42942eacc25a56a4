"""The teleoperation window: the live microscope image and a status overlay (pygame).

A thin front end over ``TeleopSession``: key presses go to the session by their pygame
key names; held keys repeat once per 150 ms control cycle. The window shows the frame
the operator acts on, scaled up, with the session's status lines (stage reading, step
size, threading flag, cycle, last outcome) drawn over a dark band below it. Works
headless with ``SDL_VIDEODRIVER=dummy``. pygame is an optional dependency
(``pip install 'microhook[teleop]'``).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from microhook.demo.teleop import TeleopSession

PANEL_PX = 96
"""Height of the status band below the image."""
REPEAT_DELAY_MS = 300
"""A held key starts repeating after this."""
REPEAT_INTERVAL_MS = 150
"""Then repeats once per control cycle."""


def import_pygame() -> Any:
    """pygame, imported quietly; a clear error if it is missing."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ImportError as err:
        raise ImportError(
            "the teleoperation window needs pygame: pip install 'microhook[teleop]'"
        ) from err
    return pygame


class TeleopWindow:
    """A pygame window driving one ``TeleopSession``."""

    def __init__(self, session: TeleopSession, scale: int = 2) -> None:
        if scale < 1:
            raise ValueError(f"scale: expected an integer >= 1, got {scale}")
        self.pygame = import_pygame()
        self.session = session
        self.scale = scale
        pg = self.pygame
        # Only video and fonts: initialising audio fails on machines without a sound card.
        pg.display.init()
        pg.font.init()
        height, width = session.image.shape[:2]
        self.image_size = (width * scale, height * scale)
        self.screen = pg.display.set_mode((self.image_size[0], self.image_size[1] + PANEL_PX))
        pg.display.set_caption("microhook teleop")
        pg.key.set_repeat(REPEAT_DELAY_MS, REPEAT_INTERVAL_MS)
        self.font = pg.font.Font(None, 22)
        self.clock = pg.time.Clock()

    def handle_events(self) -> None:
        """Pass pending key presses to the session; closing the window quits."""
        pg = self.pygame
        for event in pg.event.get():
            if event.type == pg.QUIT:
                self.session.quit()
            elif event.type == pg.KEYDOWN:
                self.session.handle_key(pg.key.name(event.key))
            if not self.session.running:
                break

    def draw(self) -> None:
        """Draw the current frame and the status overlay."""
        pg = self.pygame
        image = np.ascontiguousarray(self.session.image)
        height, width = image.shape[:2]
        surface = pg.image.frombuffer(image.tobytes(), (width, height), "RGB")
        self.screen.blit(pg.transform.scale(surface, self.image_size), (0, 0))
        panel = pg.Rect(0, self.image_size[1], self.image_size[0], PANEL_PX)
        self.screen.fill((20, 20, 24), panel)
        colour = (255, 200, 80) if self.session.take_over else (230, 230, 230)
        for i, line in enumerate(self.session.status_lines()):
            text = self.font.render(line, True, colour)
            self.screen.blit(text, (8, self.image_size[1] + 6 + 22 * i))
        pg.display.flip()

    def run(self, fps: int = 30) -> None:
        """Event loop until the session quits; then the window closes."""
        try:
            while self.session.running:
                self.handle_events()
                if self.session.running:
                    self.draw()
                    self.clock.tick(fps)
        finally:
            self.pygame.display.quit()
