"""ELAN preview videos: the avatar rendered from a take's coefficients, on the .eaf's clock,
read back from the MP4 by ffmpeg, and linked in the take's .eaf."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pympi
import pytest

from lsfcorpus.io.rig import write_obj
from lsfcorpus.io.tables import write_table
from lsfcorpus.report.meshrender import render_frames

RATE, N, FPS, SIZE = 100.0, 120, 25.0, 64
STEP = 60  # the jaw opens at capture frame 60, 0.6 s: video frame 15 exactly
SHAPES = ["jawOpen", "mouthSmile"]
INVALID = 32  # 0.32 s: video frame 8


def _conformance():
    """tests/io's EAF 3.0 check, written from the XSD's rules (loaded by path: tests/io
    would shadow the standard library's io as a package name)."""
    path = Path(__file__).parents[1] / "io" / "test_io_annotations.py"
    spec = importlib.util.spec_from_file_location("eaf_conformance", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.assert_valid_eaf30


def _mesh(k: int = 17) -> tuple[np.ndarray, np.ndarray]:
    """A dome facing +Z, cm: a (k x k) grid over [-5, 5]^2, triangles wound towards +Z."""
    x, y = np.meshgrid(np.linspace(-5, 5, k), np.linspace(-5, 5, k))
    z = 3.0 * np.exp(-(x**2 + y**2) / 20.0)
    v = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    i = np.arange(k * k).reshape(k, k)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    return v, np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])


def _rig(folder: Path) -> Path:
    """neutral.obj and two shapes: the lower half drops 2 cm, the centre bulges 2 cm."""
    v, f = _mesh()
    write_obj(folder / "neutral.obj", v, f)
    jaw = v.copy()
    jaw[v[:, 1] < 0, 1] -= 2.0
    write_obj(folder / "jawOpen.obj", jaw, f)
    smile = v.copy()
    smile[:, 2] += 2.0 * np.exp(-(v[:, 0] ** 2 + v[:, 1] ** 2) / 4.0)
    write_obj(folder / "mouthSmile.obj", smile, f)
    return folder


def _coefficients() -> np.ndarray:
    X = np.zeros((N, len(SHAPES)))
    X[STEP:, 0] = 1.0
    return X


def _solve_table(path: Path) -> Path:
    X = _coefficients()
    df = pd.DataFrame({"frame": np.arange(N), "time_s": np.arange(N) / RATE})
    for j, s in enumerate(SHAPES):
        df[f"bs_{s}"] = X[:, j]
    df["valid"] = True
    df.loc[INVALID, "valid"] = False  # an invalid frame is bridged, not drawn
    df.loc[INVALID, "bs_jawOpen"] = 5.0
    write_table(path, df, {"rate": RATE, "shapes": SHAPES})
    return path


def _ffmpeg() -> str:
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


def _decode(path: Path) -> tuple[np.ndarray, dict]:
    """Every frame of a video as (n, h, w, 3) uint8 by ffmpeg, and what ffmpeg says of it."""
    proc = subprocess.run([_ffmpeg(), "-hide_banner", "-i", str(path), "-f", "rawvideo",
                           "-pix_fmt", "rgb24", "pipe:1"], capture_output=True, timeout=60)
    assert proc.returncode == 0, proc.stderr.decode()
    info = proc.stderr.decode()
    stream = re.search(r"Stream #0:0.*Video: (\w+).*?, (\w+)\(.*?, (\d+)x(\d+).*?, ([\d.]+) fps",
                       info)
    hms = re.search(r"Duration: (\d+):(\d+):([\d.]+)", info)
    codec, pix, w, h, fps = stream.groups()
    w, h = int(w), int(h)
    frames = np.frombuffer(proc.stdout, np.uint8).reshape(-1, h, w, 3)
    duration = int(hms[1]) * 3600 + int(hms[2]) * 60 + float(hms[3])
    return frames, {"codec": codec, "pix_fmt": pix, "width": w, "height": h,
                    "fps": float(fps), "duration_s": duration}


def _lsf(*args, env=None):
    return subprocess.run([sys.executable, "-m", "lsfcorpus", *map(str, args)],
                          capture_output=True, text=True, timeout=300, env=env)


@pytest.fixture(scope="module")
def preview(tmp_path_factory) -> dict:
    """A 1.2 s take rendered once by the CLI, as the workflow's rule runs it."""
    root = tmp_path_factory.mktemp("preview")
    rig = _rig(root / "rig")
    table = _solve_table(root / "solve" / "A" / "IE_joy.parquet")
    out = root / "results" / "preview" / "A" / "IE_joy.mp4"
    proc = _lsf("--threads", "2", "preview", table, "--rig", rig, "--rig-units", "cm",
                "--cache-dir", root / "cache", "--fps", FPS, "--size", SIZE, "--out", out)
    assert proc.returncode == 0, proc.stderr
    return {"root": root, "rig": rig, "mp4": out, "stderr": proc.stderr}


def test_preview_frames_size_and_duration_on_the_eaf_clock(preview):
    frames, info = _decode(preview["mp4"])
    n = int(np.ceil(N * FPS / RATE))  # frame i at i / fps while before the take's end
    assert len(frames) == n == 30
    assert info["codec"] == "h264" and info["pix_fmt"] == "yuv420p"
    assert info["height"] == SIZE and info["width"] % 2 == 0
    assert info["fps"] == FPS
    assert info["duration_s"] == pytest.approx(n / FPS, abs=0.02)
    assert f"{n} frames of {info['width']}x{SIZE} at 25 fps" in preview["stderr"]


def test_preview_frames_change_where_the_coefficients_change(preview):
    frames, _ = _decode(preview["mp4"])
    f = frames.astype(np.int16)

    def moved(i: int, j: int) -> float:
        return float(np.abs(f[i] - f[j]).mean())

    before = STEP * FPS / RATE  # 15: the first video frame at or after 0.6 s
    # A still face until then (video frame 8 would show the invalid frame's wild value).
    assert max(moved(0, i) for i in range(1, int(before))) < 1.0
    assert moved(0, int(before)) > 5 * max(moved(0, int(before) - 1), 0.2)
    assert max(moved(int(before), i) for i in range(int(before) + 1, len(f))) < 1.0
    # The open jaw: the lower half of the picture changed, the upper half hardly.
    h = f.shape[1]
    lower = np.abs(f[-1, h // 2:] - f[0, h // 2:]).mean()
    upper = np.abs(f[-1, : h // 3] - f[0, : h // 3]).mean()
    assert lower > 4 * upper


def test_decoded_frames_are_the_rendered_pictures(preview, tmp_path):
    """RGB order, size and framing survive the pipe: the decoded first and last frames are
    the renderer's pictures up to the codec's loss."""
    from lsfcorpus.io.rig import load_rig

    rig = load_rig(preview["rig"], units="cm", cache_dir=tmp_path)
    X = _coefficients()[[0, -1]]
    pictures = np.stack(list(render_frames(rig.neutral, rig.faces, rig.deltas, X, SIZE)))
    frames, _ = _decode(preview["mp4"])
    assert frames.shape[1:] == pictures.shape[1:]
    for got, want in ((frames[0], pictures[0]), (frames[-1], pictures[1])):
        assert np.abs(got.astype(np.int16) - want).mean() < 4.0
    # the picture is a face on a background, not one colour
    assert pictures[0].std() > 20


def _annotate_table(path: Path) -> Path:
    labels = np.array(["neutral"] * STEP + ["joy"] * (N - STEP), dtype=object)
    df = pd.DataFrame({"label_hmm": labels, "confidence_hmm": np.full(N, 0.9),
                       "label_manual": np.full(N, None, dtype=object)})
    write_table(path, df, {"rate": RATE})
    return path


def test_eaf_links_the_preview_as_media_and_the_capture_as_a_secondary_file(preview):
    root = preview["root"]
    capture = root / "captures" / "A" / "IE_joy.c3d"
    capture.parent.mkdir(parents=True)
    capture.write_bytes(b"capture")
    table = _annotate_table(root / "annotate" / "A" / "IE_joy.parquet")
    eaf_path = root / "results" / "elan" / "A" / "IE_joy.eaf"
    proc = _lsf("elan", table, "--capture", capture, "--preview", preview["mp4"],
                "--labels", "neutral", "joy", "--out", eaf_path)
    assert proc.returncode == 0, proc.stderr
    root_el = _conformance()(eaf_path)
    header = root_el.find("HEADER")
    assert [c.tag for c in header][:2] == ["MEDIA_DESCRIPTOR", "LINKED_FILE_DESCRIPTOR"]
    eaf = pympi.Elan.Eaf(str(eaf_path))
    (md,) = eaf.media_descriptors
    assert md["MEDIA_URL"] == preview["mp4"].resolve().as_uri()
    assert md["MEDIA_URL"].startswith("file:///")
    assert md["MIME_TYPE"] == "video/mp4"
    assert md["RELATIVE_MEDIA_URL"] == "../../preview/A/IE_joy.mp4"
    assert (eaf_path.parent / md["RELATIVE_MEDIA_URL"]).resolve() == preview["mp4"].resolve()
    (lf,) = eaf.linked_file_descriptors
    assert lf["LINK_URL"] == capture.resolve().as_uri()
    assert lf["RELATIVE_LINK_URL"] == "../../../captures/A/IE_joy.c3d"
    assert (eaf_path.parent / lf["RELATIVE_LINK_URL"]).resolve() == capture.resolve()
    assert lf["ASSOCIATED_WITH"] == md["MEDIA_URL"]
    assert lf["MIME_TYPE"] == "application/octet-stream"
    # The annotations and the video share their origin: the joy segment starts at 0.6 s,
    # the first video frame showing the open jaw (frame 15 at 15 / 25 s).
    joy = [a for a in eaf.get_annotation_data_for_tier("auto_emotion") if a[2] == "joy"]
    assert joy[0][0] == 600
    xsd = os.environ.get("EAF_XSD")
    if xsd and shutil.which("xmllint"):
        check = subprocess.run(["xmllint", "--noout", "--schema", xsd, str(eaf_path)],
                               capture_output=True, text=True)
        assert check.returncode == 0, check.stderr


def test_preview_without_ffmpeg_is_one_line(preview, tmp_path):
    table = _solve_table(tmp_path / "IE_joy.parquet")
    env = {**os.environ, "IMAGEIO_FFMPEG_EXE": str(tmp_path / "no-ffmpeg")}
    proc = _lsf("preview", table, "--rig", preview["rig"], "--cache-dir", tmp_path,
                "--size", SIZE, "--out", tmp_path / "x.mp4", env=env)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lsfcorpus preview: error: "), lines
    assert "ffmpeg: not an executable file" in lines[0] and "Fix: " in lines[0]
    assert not (tmp_path / "x.mp4").exists()
    proc = _lsf("preview", table, "--rig", preview["rig"], "--cache-dir", tmp_path,
                "--size", "63", "--out", tmp_path / "x.mp4")
    assert proc.returncode == 2 and "size: 63 pixels: the height must be even" in proc.stderr
