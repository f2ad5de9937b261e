"""The exactness tests once more in single precision, the library's default.

The suite runs in float64 so that oracles compare tightly (``conftest.py``); users run in
float32, where incremental table statistics round differently.  One enumeration test per
mechanism runs again in a subprocess with ``BEHAVIORZOO_TEST_FLOAT32=1``: the ddCRP link sweep
with latent actions, the subgoal component with time-step customers, and the CRP label sweep
alternating with split-merge moves.  (All of them pass in float32; this subset keeps the
suite's time budget.)
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXACTNESS_TESTS = [
    "tests/models/test_policy_models.py::"
    "test_joint_posterior_over_partition_and_actions_matches_enumeration[ddcrp]",
    "tests/models/test_subgoal_models.py::"
    "test_joint_posterior_over_partition_and_subgoals_matches_enumeration[ddbnirl_t]",
    "tests/inference/test_split_merge.py::test_alternating_with_gibbs_matches_enumeration",
]


@pytest.mark.slow
def test_exactness_in_float32():
    env = {**os.environ, "BEHAVIORZOO_TEST_FLOAT32": "1"}
    res = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *EXACTNESS_TESTS],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
    assert f"{len(EXACTNESS_TESTS)} passed" in res.stdout


def test_float32_switch_is_honoured():
    """The subprocess above really runs in single precision."""
    code = "import jax, tests.conftest; print(jax.config.jax_enable_x64)"
    env = {**os.environ, "BEHAVIORZOO_TEST_FLOAT32": "1"}
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert res.stdout.strip() == "False", res.stderr
