"""Compile once: a second fit with the same shapes reuses the compiled sampler."""

import jax
import numpy as np
from jax import monitoring

from behaviorzoo.datasets import gridworld, sample_trajectories
from behaviorzoo.inference import fit
from behaviorzoo.inference.compile_cache import use_process_cache
from behaviorzoo.models import policy_recognition

_EVENTS: list[str] = []
monitoring.register_event_listener(lambda name, **kw: _EVENTS.append(name))


def _count(name):
    return sum(1 for e in _EVENTS if e == f"/jax/compilation_cache/{name}")


def _fit(demos, mdp, seed):
    return fit(
        policy_recognition.static_model,
        demos.replace(actions=None),
        mdp=mdp,
        num_samples=20,
        num_warmup=5,
        num_chains=1,
        seed=seed,
        progress_bar=False,
    )


def test_second_fit_with_other_data_reads_the_compiled_sampler():
    mdp = gridworld(3, 3, actions=4, slip=0.1)
    policy = np.tile([0.55, 0.25, 0.1, 0.1], (9, 1))
    first = sample_trajectories(jax.random.PRNGKey(0), mdp, policy, 4, 5)
    other = sample_trajectories(jax.random.PRNGKey(1), mdp, policy, 4, 5)
    assert not np.array_equal(np.asarray(first.states), np.asarray(other.states))
    _fit(first, mdp, seed=0)
    assert use_process_cache() is not None  # fit switched the process cache on
    _EVENTS.clear()
    idata = _fit(other, mdp, seed=1)
    # Every program of the second fit was found in the cache: the sampling loop (and the
    # set-up) read back, nothing compiled and written anew -- which also shows that no data
    # value is baked into the compiled program.
    assert _count("cache_hits") >= 1
    assert _count("cache_misses") == 0
    assert np.all(np.isfinite(idata.sample_stats["log_joint"].values))
