"""Tests run in double precision so that oracles can be compared tightly; the CLI and notebook
tests run in subprocesses with the library's default single precision, and so do the exactness
tests a second time (``tests/test_float32.py`` sets ``BEHAVIORZOO_TEST_FLOAT32=1``)."""

import os

import jax
import numpy as np
import pytest

FLOAT32 = os.environ.get("BEHAVIORZOO_TEST_FLOAT32") == "1"
jax.config.update("jax_enable_x64", not FLOAT32)


# The heaviest files first (seconds on the 2-core machine, longest first), the rest in
# collection order: ``make test`` hands the two workers whole files in this order
# (``--dist loadfile --no-loadscope-reorder``; xdist would otherwise sort the files by their
# number of tests and leave these few-test, long files for the end, one worker idle meanwhile).
HEAVY_FIRST = (
    "tests/test_notebooks.py",  # ≈ 360 s
    "tests/inference/test_subgoal_experiments.py",
    "tests/inference/test_experiments.py",
    "tests/inference/test_partition.py",
    "tests/models/test_policy_models.py",
    "tests/inference/test_chain_methods.py",
    "tests/inference/test_hmc_gibbs.py",
    "tests/models/test_subgoal_models.py",
    "tests/inference/test_cli.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {path: i for i, path in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(HEAVY_FIRST)))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's caches of compiled programs after each test module: the suite runs in one
    process, and the executables of earlier modules are never needed again."""
    yield
    jax.clear_caches()
