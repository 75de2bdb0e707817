"""Hand-made corpus takes and a Live Link Face CSV reader shared by the corpus tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from lsfcorpus.corpus.dataset import TakeFrames

SHAPES = ["jawOpen", "mouthSmile_L"]


def make_take(actor, take, n=50, rate=100.0, seed=0):
    rng = np.random.default_rng(seed)
    coef = pd.DataFrame({"frame": np.arange(n), "time_s": np.arange(n) / rate})
    for s in SHAPES:
        coef[f"bs_{s}"] = rng.random(n)
    coef["marker_rmse_mm"] = rng.random(n)
    coef["valid"] = True
    coef.loc[3, "valid"] = False
    auto = np.array(["neutral"] * 20 + ["joy"] * 30, dtype=object)
    auto[3] = None
    manual = np.array(["neutral"] * 25 + ["joy"] * 25, dtype=object)
    ann = pd.DataFrame(
        {
            "label_hmm": auto,
            "confidence_hmm": np.linspace(0.5, 1, n),
            "label_disc": auto,
            "confidence_disc": np.full(n, 0.9),
            "label_manual": manual,
        }
    )
    return TakeFrames(actor, take, take.split("_")[0], "joy", coef, ann, rate)


# A reader written from the Live Link Face format: Timecode HH:MM:SS:FF.mmm with FF the
# frame at 60 fps and mmm thousandths of a frame (read as Unreal's importer does: seconds +
# frame / 60), BlendShapeCount, then the 61 values by position.
LLF_HEADER = (
    "Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,EyeLookInLeft,EyeLookOutLeft,"
    "EyeLookUpLeft,EyeSquintLeft,EyeWideLeft,EyeBlinkRight,EyeLookDownRight,EyeLookInRight,"
    "EyeLookOutRight,EyeLookUpRight,EyeSquintRight,EyeWideRight,JawForward,JawRight,JawLeft,"
    "JawOpen,MouthClose,MouthFunnel,MouthPucker,MouthRight,MouthLeft,MouthSmileLeft,"
    "MouthSmileRight,MouthFrownLeft,MouthFrownRight,MouthDimpleLeft,MouthDimpleRight,"
    "MouthStretchLeft,MouthStretchRight,MouthRollLower,MouthRollUpper,MouthShrugLower,"
    "MouthShrugUpper,MouthPressLeft,MouthPressRight,MouthLowerDownLeft,MouthLowerDownRight,"
    "MouthUpperUpLeft,MouthUpperUpRight,BrowDownLeft,BrowDownRight,BrowInnerUp,BrowOuterUpLeft,"
    "BrowOuterUpRight,CheekPuff,CheekSquintLeft,CheekSquintRight,NoseSneerLeft,NoseSneerRight,"
    "TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,"
    "RightEyePitch,RightEyeRoll"
).split(",")


def read_live_link(path: Path) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """(header, seconds, BlendShapeCount, values (rows, 61)) of a Live Link Face CSV."""
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    seconds, counts, values = [], [], []
    for line in lines[1:]:
        cells = line.split(",")
        assert len(cells) == 63, f"{len(cells)} cells"
        hh, mm, ss, frame = cells[0].split(":")
        ff, sub = frame.split(".")
        assert len(hh) == len(mm) == len(ss) == len(ff) == 2 and len(sub) == 3
        assert int(mm) < 60 and int(ss) < 60 and int(ff) < 60
        seconds.append(int(hh) * 3600 + int(mm) * 60 + int(ss) + (int(ff) + int(sub) / 1000) / 60)
        counts.append(int(cells[1]))
        values.append([float(c) for c in cells[2:]])
    return header, np.array(seconds), np.array(counts), np.array(values)
