"""Every kernel under plain ``numpyro.infer.MCMC`` with ``chain_method`` in {"sequential",
"parallel", "vectorized"} (two host devices), then ``arviz.from_numpyro``: every method's
draws match the exact posterior, and the methods agree with each other in distribution.

The posterior means of the log joint and of the number of tables, from each method's two
chains, are compared with their exact values -- enumeration of every partition (labels, or
ddCRP links) and every assignment of the latent actions, weighted by the collapsed joint
``collapsed.collapsed_log_joint`` (whose agreement with the models' densities and with
independent formulas is tested in ``test_gibbs.py``, ``tests/models`` and
``test_geweke_full.py``) -- and with
each other, within their Monte Carlo errors (ArviZ's MCSE) at a declared false-alarm rate.

Each method runs from its own PRNG key.  With one key for all three, numpyro hands every
method the same per-chain keys and the kernel computes the same draws bit for bit (up to
floating-point rounding), so a comparison between the methods alone could never fail --
whatever the kernel did; the exact values are what makes a wrong kernel fail here.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.stats import norm

FALSE_ALARM = 1e-3
METHODS = ("sequential", "parallel", "vectorized")
NUM_WARMUP, NUM_SAMPLES = 100, 3000

SCRIPT = r"""
import itertools, json, os, sys
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax
jax.config.update("jax_enable_x64", True)
import arviz as az
import numpy as np
from numpyro.infer import MCMC
from scipy.sparse.csgraph import connected_components
from behaviorzoo.datasets import MDP, Trajectories
from behaviorzoo.inference.numpyro.kernels import CollapsedGibbs
from behaviorzoo.inference.numpyro.trace import read_model
from behaviorzoo.inference.samplers import collapsed, partition as part
from behaviorzoo.models import policy_recognition as pr, priors, subgoal as sg

methods, tests_dir = sys.argv[1].split(","), sys.argv[2]
num_warmup, num_samples = int(sys.argv[3]), int(sys.argv[4])
sys.path.insert(0, tests_dir)
from stats_helpers import set_partitions

assert jax.local_device_count() == 2
# As ``fit`` does: "sequential" builds a new sampling loop per chain, whose second compilation
# is then a read of the first (the same program).
from behaviorzoo.inference.compile_cache import use_process_cache
use_process_cache()
rng = np.random.default_rng(11)
mdp = MDP(transitions=rng.dirichlet(np.ones(3) * 0.7, size=(3, 2)),
          coords=np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
states = Trajectories(states=np.array([[0, 1, 2], [2, 1, 0]]))
pairs = Trajectories(states=np.array([[0, 1, 2], [2, 1, 0]]),
                     actions=np.array([[0, 1, 1], [1, 0, 0]]))
cases = {
    "static": (pr.static_model, states, {"mdp": mdp, "alpha": 0.8}),
    "dpmm": (pr.dpmm_model, states, {"mdp": mdp, "concentration": 0.7}),
    "pitman-yor": (pr.partition_model, states,
                   {"mdp": mdp, "prior": priors.PitmanYorProcess(3, 0.7, 0.3)}),
    "ddcrp": (pr.ddcrp_model, states, {"mdp": mdp, "self_weight": 0.9}),
    "bnirl": (sg.bnirl_model, pairs, {"mdp": mdp, "discount": 0.8, "beta": 2.0}),
    "ddbnirl-t": (sg.ddbnirl_t_model, pairs, {"mdp": mdp, "discount": 0.8, "beta": 2.0}),
}


def exact_means(model, demos, kw):
    # Posterior means of the log joint and the number of tables, by enumeration.
    problem = read_model(model, (demos,), kw)
    spec, data, params = problem.spec, problem.data, problem.params
    M = spec.num_customers
    if spec.sweep == part.SWEEP_FIXED:
        links = np.arange(M)[None]
        labels = links
    elif spec.sweep == part.SWEEP_LABELS:
        labels = np.array(set_partitions(M))
        links = np.broadcast_to(np.arange(M), labels.shape)
    else:  # every link vector the prior allows; tables are the link graph's components
        lw = np.asarray(spec.prior.log_weights)
        links = np.array(list(itertools.product(*[np.flatnonzero(np.isfinite(r)) for r in lw])))
        eye = np.eye(M, dtype=bool)
        labels = np.array([
            connected_components(eye | (c[:, None] == np.arange(M)), connection="weak")[1]
            for c in links])
    comp = data.component
    if "latent" in comp:  # Part I: every assignment of the latent actions
        latent = np.asarray(comp["latent"])
        A = comp["log_lik"].shape[1]
        combos = np.array(list(itertools.product(range(A), repeat=int(latent.sum()))))
        acts = np.tile(np.asarray(comp["observed_actions"]), (len(combos), 1))
        acts[:, latent] = combos
    else:
        acts = np.zeros((1, 0), np.int32)
    i, j = np.meshgrid(np.arange(len(labels)), np.arange(len(acts)), indexing="ij")
    i, j = i.ravel(), j.ravel()
    def log_joint(z, c, a):
        return collapsed.collapsed_log_joint(spec, data, params, z, c, a)

    lj = jax.jit(jax.vmap(log_joint))(
        labels[i].astype(np.int32), links[i].astype(np.int32), acts[j].astype(np.int32))
    lj = np.asarray(lj)
    p = np.exp(lj - lj.max())
    p /= p.sum()
    num_tables = np.array([len(np.unique(z)) for z in labels])[i]
    out = {"log_joint": float(p @ lj)}
    if spec.sweep != part.SWEEP_FIXED:
        out["num_tables"] = float(p @ num_tables)
    return out


out = {}
for name, (model, demos, kw) in cases.items():
    out[f"{name}/exact"] = exact_means(model, demos, kw)
    for n, method in enumerate(methods):
        mcmc = MCMC(CollapsedGibbs(model), num_warmup=num_warmup, num_samples=num_samples,
                    num_chains=2, chain_method=method, progress_bar=False)
        mcmc.run(jax.random.PRNGKey(1 + n), demos, extra_fields=("log_joint",), **kw)
        idata = az.from_numpyro(mcmc, log_likelihood=False)
        lj = np.asarray(mcmc.get_extra_fields(group_by_chain=True)["log_joint"])
        stats = {"log_joint": lj}
        if "num_tables" in idata.posterior:
            stats["num_tables"] = idata.posterior["num_tables"].values.astype(float)
        row = {}
        for k, v in stats.items():
            row[k] = [float(v.mean()), float(az.mcse(az.convert_to_dataset(v))["x"])]
        out[f"{name}/{method}"] = row
print(json.dumps(out))
"""


def run_script(methods=METHODS, num_warmup=NUM_WARMUP, num_samples=NUM_SAMPLES, prelude=""):
    """Run :data:`SCRIPT` in a fresh process (two host devices); ``prelude``: code run after
    the imports (used to try deliberately broken kernels)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    script = SCRIPT.replace(
        "assert jax.local_device_count() == 2", prelude + "\nassert jax.local_device_count() == 2"
    )
    tests_dir = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    args = [",".join(methods), tests_dir, str(num_warmup), str(num_samples)]
    res = subprocess.run(
        [sys.executable, "-c", script, *args], capture_output=True, text=True, env=env, timeout=900
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def comparisons(summaries):
    """``(what, z)`` for every method against the exact value and every pair of methods."""
    names = sorted({k.split("/")[0] for k in summaries})
    out = []
    for name in names:
        exact = summaries[f"{name}/exact"]
        for stat, value in exact.items():
            for i, a in enumerate(METHODS):
                ma, sa = summaries[f"{name}/{a}"][stat]
                out.append(((name, stat, a, "exact", ma, value), (ma - value) / sa))
                for b in METHODS[i + 1 :]:
                    mb, sb = summaries[f"{name}/{b}"][stat]
                    out.append(((name, stat, a, b, ma, mb), (ma - mb) / np.sqrt(sa**2 + sb**2)))
    return out


@pytest.fixture(scope="module")
def summaries():
    return run_script()


def test_chain_methods_match_the_exact_posterior_and_agree(summaries):
    found = comparisons(summaries)
    threshold = norm.isf(FALSE_ALARM / (2 * len(found)))  # Bonferroni, two-sided
    bad = [(what, round(z, 2)) for what, z in found if not abs(z) < threshold]
    assert not bad, (bad, threshold)
