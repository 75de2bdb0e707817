"""``python -m lsfcorpus``: the same command as ``lsfcorpus``, without needing it on PATH."""

import sys

from lsfcorpus.cli import main

sys.exit(main())
