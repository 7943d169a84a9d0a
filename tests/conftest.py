"""Fixtures shared by the test modules."""

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: every test sees the same random configurations."""
    return np.random.default_rng(20240607)
