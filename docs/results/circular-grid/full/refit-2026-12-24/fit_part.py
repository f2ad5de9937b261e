import sys

from behaviorzoo.inference.workflows.experiments import policy_recognition as ex

n = int(sys.argv[1])
ex.reproduce_circular_grid(
    f"/tmp/prof/cgpart_{n}", full=True, methods=("bayesian_irl",), sizes=(n,), repetitions=10
)
