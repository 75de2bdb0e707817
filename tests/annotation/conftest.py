"""Make the annotation test helpers (synth_annotation) importable."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
