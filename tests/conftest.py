"""Tests run in double precision so that oracles can be compared tightly; the CLI and notebook
tests run in subprocesses with the library's default single precision."""

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
