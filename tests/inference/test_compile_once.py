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


def test_compiled_code_is_released_before_the_mappings_run_out(monkeypatch):
    """A loop of fits keeps every compiled program mapped; past half the kernel's allowance
    the runner empties JAX's caches, which frees the mappings, and the fit after that still
    gives the same draws (its program is read back from the process cache)."""
    from behaviorzoo.inference import compile_cache

    mdp = gridworld(3, 3, actions=4, slip=0.1)
    policy = np.tile([0.55, 0.25, 0.1, 0.1], (9, 1))
    sizes = [sample_trajectories(jax.random.PRNGKey(n), mdp, policy, n, 4) for n in (2, 3)]
    before = compile_cache.mapping_count()
    if before is None:  # not Linux: nothing to count, nothing to release
        assert not compile_cache.release_compiled_code()
        return
    reference = _fit(sizes[0], mdp, seed=7)  # sizes 2 and 3 compile new samplers
    _fit(sizes[1], mdp, seed=1)
    held = compile_cache.mapping_count()
    assert held > before  # the programs stay mapped
    # far below the allowance: nothing happens
    assert not compile_cache.release_compiled_code()
    assert compile_cache.mapping_count() >= held - 50
    # an allowance the process already holds more than half of: the caches are emptied
    monkeypatch.setattr(compile_cache, "mapping_limit", lambda: held)
    with np.testing.assert_raises(ValueError):
        compile_cache.release_compiled_code(0.0)
    said = []
    assert compile_cache.release_compiled_code(log=said.append)
    freed = held - compile_cache.mapping_count()
    assert freed > 0.3 * (held - before), (before, held, freed)
    assert said and "memory mappings" in said[0]
    # fit itself releases when crowded, and what it computes does not change
    monkeypatch.setattr(compile_cache, "mapping_limit", lambda: 2)
    again = _fit(sizes[0], mdp, seed=7)
    np.testing.assert_array_equal(
        reference.sample_stats["log_joint"].values, again.sample_stats["log_joint"].values
    )
