"""What the Part II experiment tests (``tests/inference/test_subgoal_experiments*.py``) share:
the toy sampling settings, the columns of an error table, and a CSV reader."""

import csv

#: Collapsed-sampler settings of the smoke runs.
TOY = {"num_samples": 20, "num_warmup": 5, "num_chains": 1}
#: The columns of an experiment's error table (``results.csv``).
COLUMNS = [
    "method",
    "num_demonstrations",
    "error_all",
    "error_unvisited",
    "error_all_se",
    "error_unvisited_se",
    "num_repetitions",
]


def read_table(path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))
