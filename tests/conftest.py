"""Shared fixtures: where the samples and the shared corpus are."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "data" / "samples"
CORPUS = ROOT.parent / "shared" / "corpus"


@pytest.fixture(scope="session")
def samples() -> Path:
    return SAMPLES


@pytest.fixture(scope="session")
def corpus() -> Path:
    """The shared corpus; tests that need it skip cleanly where it is absent."""
    if not CORPUS.is_dir():
        pytest.skip("../shared/corpus not present")
    return CORPUS


@pytest.fixture(scope="session")
def sample_dataset(tmp_path_factory) -> Path:
    """A small dataset built from data/samples/ with rendered stand-in tiles (gsd 0.5 m).

    Returns the dataset folder; its tiles are in the sibling folder ``tiles``.
    """
    from cityweaver.data.build import BuildOptions, build_dataset
    from cityweaver.imagery.render import render_ortho

    root = tmp_path_factory.mktemp("sample_dataset")
    gml = sorted(SAMPLES.glob("*.gml"))  # the three PLATEAU files, whatever else lies there
    render_ortho(gml, root / "tiles", gsd=0.5)
    out = root / "dataset"
    build_dataset(gml, out, BuildOptions(images=str(root / "tiles"), progress=False))
    return out
