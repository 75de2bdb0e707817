"""Preview videos of a take for ELAN: the avatar posed by its solved coefficients.

The video runs on the clock of the take's ``.eaf``: frame ``i`` shows the face at time
``i / fps`` from the take's first frame (the time origin of every ELAN annotation, capture
frame ``k`` being at ``k / rate``), the coefficients linearly interpolated between the
capture's valid frames. Frames come from :func:`lsfcorpus.report.meshrender.render_frames`
and are piped as raw RGB to the static ffmpeg of ``imageio-ffmpeg`` (H.264, yuv420p, MP4
with the index first), so nothing is installed beside the Python package.
"""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import tempfile
from fractions import Fraction
from pathlib import Path

import numpy as np

from lsfcorpus.errors import InputError
from lsfcorpus.io.atomic import atomic_path
from lsfcorpus.report.meshrender import frame_box, render_frames

__all__ = ["ffmpeg_exe", "resample_coefficients", "video_times", "write_preview"]

_FIX_FFMPEG = ("reinstall lsfcorpus with its dependencies (make setup installs imageio-ffmpeg), "
               "point IMAGEIO_FFMPEG_EXE at an ffmpeg with libx264, or set "
               "elan.preview.enabled: false")


def ffmpeg_exe() -> str:
    """The ffmpeg binary shipped by ``imageio-ffmpeg`` (or ``IMAGEIO_FFMPEG_EXE``)."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise InputError(None, "ffmpeg", "the imageio-ffmpeg package is not installed",
                         _FIX_FFMPEG) from None
    try:
        exe = imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError as exc:
        raise InputError(None, "ffmpeg", f"no ffmpeg binary found ({exc})", _FIX_FFMPEG) from None
    found = shutil.which(exe)  # a name on PATH, or a path, as IMAGEIO_FFMPEG_EXE may give
    if found is None:
        raise InputError(exe, "ffmpeg", "not an executable file", _FIX_FFMPEG)
    return found


def video_times(n_frames: int, rate: float, fps: float) -> np.ndarray:
    """Times (s) of the video frames: ``i / fps`` for every ``i`` with ``i / fps`` before the
    take's end ``n_frames / rate`` (the end of its last ELAN annotation)."""
    n = int(np.ceil(n_frames * fps / rate - 1e-9))
    return np.arange(max(n, 1)) / fps


def resample_coefficients(X: np.ndarray, rate: float, times: np.ndarray) -> np.ndarray:
    """Coefficients (len(times), b) at ``times`` from the capture's (n, b) at ``k / rate``:
    linear between valid (finite) frames, held before the first and after the last."""
    X = np.asarray(X, dtype=np.float64)
    ok = np.flatnonzero(np.isfinite(X).all(axis=1))
    if ok.size == 0:
        raise InputError(None, "coefficients", "no valid frame to draw",
                         "check the take's solve (every frame is invalid)")
    t = ok / float(rate)
    return np.column_stack([np.interp(times, t, X[ok, j]) for j in range(X.shape[1])])


def write_preview(
    path: str | Path,
    neutral: np.ndarray,
    faces: np.ndarray,
    deltas: np.ndarray,
    X: np.ndarray,
    rate: float,
    *,
    fps: float = 25.0,
    size: int = 480,
    threads: int = 1,
) -> dict[str, float | int]:
    """Render a take's preview MP4 (H.264, ``size`` pixels high) atomically.

    ``X`` (n_frames, b) are the take's coefficients at ``rate`` Hz (NaN rows: invalid
    frames, bridged). Returns ``frames``, ``width``, ``height``, ``fps`` and ``duration_s``.
    """
    if size % 2 or size < 16:
        raise InputError(None, "size", f"{size} pixels: the height must be even and >= 16",
                         "give an even size (elan.preview.size), e.g. 480")
    if not fps > 0:
        raise InputError(None, "fps", f"{fps}: not a positive frame rate",
                         "give elan.preview.fps > 0, e.g. 25")
    exe = ffmpeg_exe()
    times = video_times(len(X), rate, fps)
    Y = resample_coefficients(X, rate, times)
    _, _, width = frame_box(neutral, faces, size)
    clock = Fraction(fps).limit_denominator(1001)
    path = Path(path)
    with atomic_path(path) as tmp, tempfile.TemporaryFile() as log:
        cmd = [exe, "-hide_banner", "-loglevel", "error", "-y",
               "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{size}",
               "-framerate", f"{clock.numerator}/{clock.denominator}", "-i", "pipe:0",
               "-an", "-c:v", "libx264", "-preset", "veryfast", "-pix_fmt", "yuv420p",
               "-threads", str(max(int(threads), 1)), "-fflags", "+bitexact",
               "-movflags", "+faststart", "-f", "mp4", str(tmp)]
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                stderr=log)
        try:
            for img in render_frames(neutral, faces, deltas, Y, size):
                proc.stdin.write(img.data)
        except BrokenPipeError:
            pass  # ffmpeg stopped: its message is in the log
        finally:
            with contextlib.suppress(BrokenPipeError):
                proc.stdin.close()
            code = proc.wait()
        if code != 0:
            log.seek(0)
            lines = log.read().decode(errors="replace").strip().splitlines()
            raise InputError(exe, "ffmpeg", f"the encoder failed (exit {code}: "
                             f"{lines[-1] if lines else 'no message'})", _FIX_FFMPEG)
    return {"frames": len(times), "width": width, "height": size, "fps": float(fps),
            "duration_s": len(times) / float(fps)}
