"""Part II active learning end to end at toy size.

(The Part II experiments are split over ``test_subgoal_experiments*.py``, one file per
experiment family, so that ``make test``'s ``--dist loadfile`` can spread them over its
workers: together they are the suite's longest file.)
"""

import csv

from subgoal_experiment_helpers import TOY, read_table

from behaviorzoo.inference.workflows.experiments import subgoal_active as sa


def test_subgoal_active_pairs_strategies_and_resumes_from_its_cells(tmp_path):
    """The active-learning experiment: paired strategies (identical curves before any
    query), paired-difference intervals in results.csv, and a rerun that keeps the cells it
    finds and recomputes a missing one to the same numbers."""
    kw = dict(
        environments=("local",),
        num_queries=1,
        repetitions=2,
        answer_lengths=(3,),
        initial_length=3,
        sampling=TOY,
        num_states=15,
        # Data sizes 3 and 6 steps on 15 states, as in tests/inference/test_active.py: with
        # fit's process cache neither compiles again when that module ran first.
    )
    lines = []
    rows = sa.reproduce_subgoal_active(tmp_path / "run", log=lines.append, **kw)
    assert len(lines) == 6 and not any("kept" in line for line in lines)
    table = read_table(tmp_path / "run" / "results.csv")
    assert {"diff_vs_random_all_ci_low", "diff_vs_random_unvisited_ci_high"} <= set(table[0])
    for r in rows:
        if r["strategy"] != "random":
            if r["num_queries"] == 0:  # the same MDP, start demonstration and fit seed
                assert r["diff_vs_random_all"] == 0.0 == r["diff_vs_random_unvisited"]
            else:
                lo, m, hi = (r[f"diff_vs_random_all{k}"] for k in ("_ci_low", "", "_ci_high"))
                assert lo <= m <= hi
    paired = read_table(tmp_path / "run" / "paired.csv")
    assert {p["comparison"] for p in paired} == {
        "entropy - random",
        "information - random",
        "entropy - information",
    }
    cells = read_table(tmp_path / "run" / "cells.csv")
    assert len(cells) == 3 * 2 * 2  # strategies x repetitions x (before + after the query)
    # Resume: drop one cell; the rerun keeps five and recomputes that one identically.
    kept = [c for c in cells if not (c["strategy"] == "entropy" and c["mdp"] == "1")]
    with open(tmp_path / "run" / "cells.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(cells[0]))
        writer.writeheader()
        writer.writerows(kept)
    lines.clear()
    again = sa.reproduce_subgoal_active(tmp_path / "run", log=lines.append, **kw)
    assert sum("kept from cells.csv" in line for line in lines) == 5
    assert [line for line in lines if "kept" not in line][0].startswith("  local L=3 mdp=1 entropy")
    assert str(again) == str(rows)  # the same numbers (str: NaN == NaN)

    def values(rows):  # the cell tables without the wall times
        return sorted(tuple(v for k, v in r.items() if k != "seconds") for r in rows)

    assert values(read_table(tmp_path / "run" / "cells.csv")) == values(cells)
