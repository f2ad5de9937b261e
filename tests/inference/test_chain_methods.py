"""Every kernel under plain ``numpyro.infer.MCMC`` with ``chain_method`` in {"sequential",
"parallel", "vectorized"} (two host devices), then ``arviz.from_numpyro``: the draws agree in
distribution across methods (posterior means of label-invariant statistics within their Monte
Carlo error, at a declared false-alarm rate)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.stats import norm

FALSE_ALARM = 1e-3
METHODS = ("sequential", "parallel", "vectorized")

SCRIPT = r"""
import json, os, sys
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax
jax.config.update("jax_enable_x64", True)
import arviz as az
import numpy as np
from numpyro.infer import MCMC
from behaviorzoo.datasets import MDP, Trajectories
from behaviorzoo.inference.mcmc import CollapsedGibbs
from behaviorzoo.models import policy_recognition as pr, priors, subgoal as sg

assert jax.local_device_count() == 2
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
out = {}
for name, (model, demos, kw) in cases.items():
    for method in sys.argv[1].split(","):
        mcmc = MCMC(CollapsedGibbs(model), num_warmup=100, num_samples=1500, num_chains=2,
                    chain_method=method, progress_bar=False)
        mcmc.run(jax.random.PRNGKey(1), demos, extra_fields=("log_joint",), **kw)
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


@pytest.fixture(scope="module")
def summaries():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    res = subprocess.run(
        [sys.executable, "-c", SCRIPT, ",".join(METHODS)],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_chain_methods_agree_in_distribution(summaries):
    names = sorted({k.split("/")[0] for k in summaries})
    comparisons = [
        (name, stat, a, b)
        for name in names
        for stat in summaries[f"{name}/sequential"]
        for i, a in enumerate(METHODS)
        for b in METHODS[i + 1 :]
    ]
    threshold = norm.isf(FALSE_ALARM / (2 * len(comparisons)))  # Bonferroni, two-sided
    for name, stat, a, b in comparisons:
        (ma, sa), (mb, sb) = summaries[f"{name}/{a}"][stat], summaries[f"{name}/{b}"][stat]
        z = (ma - mb) / np.sqrt(sa**2 + sb**2 + 1e-300)
        assert abs(z) < threshold, (name, stat, a, b, ma, mb)
