"""The Examples sections of the io modules run as doctests."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = [
    "lsfcorpus.io.markers",
    "lsfcorpus.io.markertake",
    "lsfcorpus.io.c3dfallback",
    "lsfcorpus.io.rig",
    "lsfcorpus.io.mesh",
    "lsfcorpus.io.markermap",
    "lsfcorpus.io.annotations",
    "lsfcorpus.io.atomic",
    "lsfcorpus.errors",
]


@pytest.mark.parametrize("name", MODULES)
def test_examples(name):
    result = doctest.testmod(importlib.import_module(name),
                             optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0
