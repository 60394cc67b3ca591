"""Videos that browsers play: H.264 in ``yuv420p`` through the ffmpeg that ``imageio-ffmpeg``
ships in its wheel (no system ffmpeg, no ``cv2.VideoWriter`` mp4v)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import PhysheadError


class VideoError(PhysheadError):
    """A video that cannot be written (no encoder, bad frame)."""


def to_uint8_srgb(image: np.ndarray) -> np.ndarray:
    """Linear RGB ``[H, W, 3]`` float → sRGB ``uint8`` (colour-science's sRGB transfer, clipped)."""
    import colour

    x = np.clip(np.asarray(image, np.float64)[..., :3], 0.0, 1.0)
    return np.round(np.asarray(colour.cctf_encoding(x, "sRGB")) * 255.0).astype(np.uint8)


class VideoWriter:
    """``with VideoWriter(path, fps) as v: v.append(frame)`` — frames ``[H, W, 3]`` uint8 sRGB,
    or float linear RGB (converted). Odd sizes are padded to even (``yuv420p`` needs even)."""

    def __init__(self, path, fps: float, *, quality: int = 8):
        self.path, self.fps, self.quality = Path(path), float(fps), quality
        self._gen = None
        self._size = None
        self.frames = 0

    def __enter__(self):
        return self

    def append(self, frame: np.ndarray) -> None:
        f = np.asarray(frame)
        if f.dtype != np.uint8:
            f = to_uint8_srgb(f)
        if f.ndim != 3 or f.shape[2] != 3:
            raise VideoError(f"{self.path}: frame {self.frames} has shape {f.shape}, expected [H, W, 3]")
        h, w = f.shape[:2]
        f = np.pad(f, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        if self._gen is None:
            self._open(f.shape[1], f.shape[0])
        elif (f.shape[1], f.shape[0]) != self._size:
            raise VideoError(f"{self.path}: frame {self.frames} is {w}×{h}, the video is "
                             f"{self._size[0]}×{self._size[1]}")
        self._gen.send(np.ascontiguousarray(f))
        self.frames += 1

    def _open(self, w: int, h: int) -> None:
        try:
            import imageio_ffmpeg
        except ImportError:
            raise VideoError("writing MP4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg)") from None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._size = (w, h)
        self._gen = imageio_ffmpeg.write_frames(
            str(self.path), (w, h), fps=self.fps, codec="libx264", pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p", quality=self.quality, macro_block_size=2,
            ffmpeg_log_level="error")
        self._gen.send(None)

    def close(self) -> None:
        if self._gen is not None:
            self._gen.close()
            self._gen = None

    def __exit__(self, *exc):
        self.close()
        return False


def write_video(path, frames, fps: float) -> Path:
    """Write an iterable of frames as an H.264 MP4; returns the path."""
    with VideoWriter(path, fps) as v:
        for f in frames:
            v.append(f)
    if v.frames == 0:
        raise VideoError(f"{path}: no frames to write")
    return Path(path)


def read_video_frames(path) -> tuple[list[np.ndarray], tuple[int, int]]:
    """Decode an MP4 back into ``uint8 [H, W, 3]`` frames (tests, comparisons)."""
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    meta = gen.__next__()
    w, h = meta["size"]
    frames = [np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in gen]
    return frames, (w, h)
