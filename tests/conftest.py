"""Tests run in double precision so that oracles can be compared tightly; the CLI and notebook
tests run in subprocesses with the library's default single precision, and so do the exactness
tests a second time (``tests/test_float32.py`` sets ``BEHAVIORZOO_TEST_FLOAT32=1``)."""

import os

import jax
import numpy as np
import pytest

FLOAT32 = os.environ.get("BEHAVIORZOO_TEST_FLOAT32") == "1"
jax.config.update("jax_enable_x64", not FLOAT32)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's caches of compiled programs after each test module: the suite runs in one
    process, and the executables of earlier modules are never needed again."""
    yield
    jax.clear_caches()
