"""Hand-made corpus takes shared by the corpus tests."""

from __future__ import annotations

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
