"""Rollout GIFs: the main camera with the instruction and the outcome written on it (issue 14), so a
reader can see how a policy fails, not only that it does."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from predroute.io import atomic_path

SIDE = 256  # frames are upscaled to this side so the text stays legible
EVERY = 3  # keep every EVERY-th step (and the last frame)


def write_gif(path: Path, frames: np.ndarray, instruction: str, outcome: str, fps: int = 10) -> Path:
    """frames: uint8 (T, S, S, 3) -> an annotated GIF at `path` (written atomically)."""
    from PIL import Image, ImageDraw

    keep = list(range(0, len(frames), EVERY))
    if keep[-1] != len(frames) - 1:
        keep.append(len(frames) - 1)
    text = textwrap.wrap(instruction, width=40)[:3]
    images = []
    for n, t in enumerate(keep):
        img = Image.fromarray(frames[t]).resize((SIDE, SIDE), Image.NEAREST)
        draw = ImageDraw.Draw(img)
        band = 12 * len(text) + 4
        draw.rectangle([0, 0, SIDE, band], fill=(0, 0, 0))
        for k, line in enumerate(text):
            draw.text((4, 2 + 12 * k), line, fill=(255, 255, 255))
        status = outcome if n == len(keep) - 1 else f"t = {t}"
        color = (90, 230, 90) if status.startswith("success") else (255, 110, 90) if n == len(keep) - 1 \
            else (255, 255, 255)
        draw.rectangle([0, SIDE - 16, SIDE, SIDE], fill=(0, 0, 0))
        draw.text((4, SIDE - 14), status, fill=color)
        images.append(img.quantize(colors=128, method=Image.Quantize.FASTOCTREE))
    durations = [int(1000 * EVERY / fps)] * (len(images) - 1) + [1500]  # hold the outcome
    with atomic_path(path, suffix=".gif") as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=durations, loop=0)
    return Path(path)
