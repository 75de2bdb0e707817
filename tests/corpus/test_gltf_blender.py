"""The workflow's .glb in a real client: Blender's own glTF importer (issue 12 §6).

Every shape key of the imported avatar is keyed at every capture frame with the corpus'
coefficient, and the mesh carries the plain material. Skipped where Blender is not installed
(Debian: ``apt-get install blender``)."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest

pytestmark = pytest.mark.slow

# Blender 3.4's importer guesses flat faces with ``np.bool`` (gone from numpy >= 1.24) under
# its default ``import_shading="NORMALS"``; "SMOOTH" keeps the file's normals without it.
SCRIPT = """
import bpy, json, sys
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=sys.argv[sys.argv.index("--") + 1], import_shading="SMOOTH")
ob = next(o for o in bpy.data.objects if o.type == "MESH" and o.data.shape_keys)
act = ob.data.shape_keys.animation_data.action
curves = {fc.data_path.split('"')[1]: [tuple(p.co) for p in fc.keyframe_points]
          for fc in act.fcurves}
print("RESULT" + json.dumps({"keys": [k.name for k in ob.data.shape_keys.key_blocks],
                             "fps": bpy.context.scene.render.fps, "curves": curves,
                             "materials": [m.name for m in ob.data.materials]}))
"""


def test_blender_imports_every_weight_of_the_corpus(study, tmp_path):
    blender = shutil.which("blender")
    if blender is None:
        pytest.skip("blender is not installed")
    script = tmp_path / "probe.py"
    script.write_text(SCRIPT)
    glb = study / "results/animation/actor01/SE_joy.glb"
    proc = subprocess.run([blender, "-b", "--python", str(script), "--", str(glb)],
                          capture_output=True, text=True, timeout=300)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    got = json.loads(lines[0][len("RESULT"):])
    frames = pd.read_parquet(study / "results/corpus/frames",
                             filters=[("actor", "=", "actor01"), ("take", "=", "SE_joy")])
    frames = frames.sort_values("frame")
    shapes = [c[3:] for c in frames.columns if c.startswith("bs_")]
    assert got["keys"] == ["Basis", *shapes]
    assert got["materials"] == ["skin"]
    valid = frames["valid"].to_numpy(bool)
    want_t = frames["time_s"].to_numpy(float) - frames["time_s"].iloc[0]
    for name in shapes:
        pts = np.array(got["curves"][name])
        assert len(pts) == len(frames), name
        np.testing.assert_allclose(pts[:, 0] / got["fps"], want_t, atol=1e-4, err_msg=name)
        np.testing.assert_allclose(pts[valid, 1], frames.loc[valid, f"bs_{name}"], atol=1e-5,
                                   err_msg=name)
