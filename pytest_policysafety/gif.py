"""An animated GIF of a counterexample's episode (``--safety-render``), its robustness so far in a
caption under each frame. Needs Pillow (the ``plots`` extra) and an environment that renders to
arrays."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .policies import Policy
from .result import Counterexample
from .spec import SafetySpec

#: A GIF keeps every k-th observation (and the last), k = ceil((T + 1) / MAX_GIF_FRAMES).
MAX_GIF_FRAMES = 200


def gif_steps(steps: int) -> list[int]:
    """The observations a GIF of a ``steps``-step episode shows: every k-th and the last,
    k = ceil((steps + 1) / MAX_GIF_FRAMES)."""
    k = math.ceil((steps + 1) / MAX_GIF_FRAMES)
    kept = list(range(0, steps + 1, k))
    return kept if kept[-1] == steps else [*kept, steps]


def render_counterexample(
    path: Path,
    spec: SafetySpec,
    policy: Policy,
    counterexample: Counterexample,
    series: Mapping[str, np.ndarray],
) -> tuple[Path | None, str]:
    """Re-run ``counterexample`` with ``render_mode="rgb_array"`` and write its frames as a GIF.

    Returns ``(path, "")``, or ``(None, why)`` when the environment does not render to arrays or
    the rendered episode differs from the counterexample (then no GIF is written). Frame ``i``
    shows observation ``gif_steps(T)[i]`` with the robustness so far in a caption, red once the
    spec is violated.
    """
    from PIL import Image, ImageFont

    try:
        font = ImageFont.load_default(size=15)
    except TypeError:  # Pillow < 10.1 has one fixed-size font
        font = ImageFont.load_default()
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame without a display
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # its banner would land in the output
    trajectory = counterexample.trajectory
    simulator = spec.simulator(render_mode="rgb_array")
    try:
        env = simulator.env
        if env.render_mode != "rgb_array":
            return None, (
                f"the environment renders with render_mode={env.render_mode!r}; make the env "
                "callable pass render_mode='rgb_array' to get a GIF"
            )
        actor = policy.bind(env.observation_space, env.action_space)
        kept = gif_steps(len(trajectory))
        wanted = set(kept)
        frames: list[Image.Image] = []
        step = 0
        rows = 0  # caption lines: the most any kept frame needs at the render's width, so all match

        def grab() -> None:
            nonlocal rows
            frame = Image.fromarray(np.asarray(env.render()))
            if not rows:
                rows = max(len(caption_lines(t, len(trajectory), series, font, frame.width)) for t in kept)
            lines = caption_lines(step, len(trajectory), series, font, frame.width)
            frames.append(_caption(frame, lines, rows, _violated_at(series, step), font))

        def rendering_actor(observation: np.ndarray) -> Any:
            nonlocal step
            if step in wanted:
                grab()
            step += 1
            return actor(observation)

        replayed = simulator.rollout(rendering_actor, trajectory.params, trajectory.seed)
        if step in wanted and len(frames) < len(kept):
            grab()  # the state after the last step
        fps = float(env.metadata.get("render_fps") or 30)
    finally:
        simulator.close()
    if not (
        np.array_equal(replayed.observations, trajectory.observations)
        and np.array_equal(np.asarray(replayed.actions), np.asarray(trajectory.actions))
    ):
        return None, "the episode re-run with render_mode='rgb_array' differs from the counterexample"
    k = kept[1] - kept[0] if len(kept) > 1 else 1
    durations = [max(20, round(1000 * k / fps))] * len(frames)
    durations[-1] = 2000  # hold the end
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=durations, loop=0)
    return path, ""


def _violated_at(series: Mapping[str, np.ndarray], step: int) -> bool:
    return any(float(v[step]) < 0 for v in series.values())


def caption_lines(
    step: int, steps: int, series: Mapping[str, np.ndarray], font: Any, width: int
) -> list[str]:
    """The GIF bar's text for ``step``: the step (and VIOLATED), then the robustness so far of
    every predicate, wrapped so that no line is wider than ``width`` pixels in ``font``."""
    head = f"step {step}/{steps}" + ("   VIOLATED" if _violated_at(series, step) else "")
    items = [
        f"{float(v[step]):+.4f}" if n == "robustness" else f"{n} {float(v[step]):+.4f}"
        for n, v in series.items()
    ]
    lines, line = [head], "robustness so far:"
    for i, item in enumerate(items):
        word = item + ("," if i < len(items) - 1 else "")
        if font.getlength(f"{line} {word}") + 12 > width and line:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}"
    return [*lines, line]


def _caption(frame: Any, lines: list[str], rows: int, violated: bool, font: Any) -> Any:
    """``frame`` (RGB) with a bar of ``rows`` text lines above it (``lines``: the step and the
    robustness so far), red when violated; returned as a palette image (a GIF frame)."""
    from PIL import Image, ImageDraw

    height = int(font.getbbox("Ag")[3]) + 5
    bar = 8 + rows * height
    out = Image.new("RGB", (frame.width, frame.height + bar), (200, 30, 30) if violated else (40, 40, 40))
    out.paste(frame.convert("RGB"), (0, bar))
    draw = ImageDraw.Draw(out)
    for i, line in enumerate(lines):
        draw.text((6, 4 + i * height), line, fill=(255, 255, 255), font=font)
    # The fixed web palette: an adaptive one per frame costs ~0.1 s a frame.
    return out.convert("P", palette=Image.Palette.WEB, dither=Image.Dither.NONE)
