"""Write RGB frames as an MP4 (imageio-ffmpeg) or an animated GIF (imageio's Pillow plugin)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from qlearn.errors import ConfigError

FORMATS = (".mp4", ".gif")


def output_path(run_dir, path=None) -> Path:
    """The file a video of the run ``run_dir`` goes to: ``path`` (checked: creatable, an
    .mp4 or .gif), or RUN/video.mp4. One-line ConfigError naming ``video`` otherwise."""
    from qlearn.experiment.run_folder import check_output_path

    path = Path(run_dir) / "video.mp4" if path is None else check_output_path(path, "video")
    if path.suffix.lower() not in FORMATS:
        raise ConfigError("video", str(path), f"allowed file types: {', '.join(FORMATS)}")
    return path


def write(frames, path: Path, fps: int = 30) -> Path:
    """Write ``frames`` (a list of [height, width, 3] uint8) to ``path`` (.mp4 or .gif)."""
    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise ConfigError("video", str(path), f"allowed file types: {', '.join(FORMATS)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [np.asarray(f, np.uint8) for f in frames]
    if path.suffix.lower() == ".gif":
        imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    else:
        with warnings.catch_warnings():
            # imageio-ffmpeg starts ffmpeg with fork + exec, which is safe; Python warns
            # about any fork in a multithreaded (JAX) process.
            warnings.filterwarnings("ignore", message=".*os.fork", category=RuntimeWarning)
            imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
    return path
