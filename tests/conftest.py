"""Fixtures shared by the test modules."""

import os

import numpy as np
import pytest

# The suite runs the solvers on CasADi's virtual machine: compiling every test problem's
# functions to C would dominate its time. tests/test_solvers.py compiles on purpose.
os.environ.setdefault("COOPMPC_COMPILE", "0")


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: every test sees the same random configurations."""
    return np.random.default_rng(20240607)
