"""Tests run in double precision so that oracles can be compared tightly; the CLI and notebook
tests run in subprocesses with the library's default single precision."""

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's caches of compiled programs after each test module: the suite runs in one
    process, and the executables of earlier modules are never needed again."""
    yield
    jax.clear_caches()

