"""One-off: the circular-grid full run's NUTS setting changed (2 x (100+100) -> 2 x (500+500)).
Only the bayesian_irl cells read it, so they are dropped and the other methods' cells get the
new settings text (their results do not depend on it); their example figures are renamed."""

import csv
import hashlib
from pathlib import Path

from behaviorzoo.inference.workflows.experiments import policy_recognition as ex

out = Path("docs/results/circular-grid/full")
sizes, reps, sampling = ex.sweep_design(True, None, None, None)


def text(nuts):
    return ex.cell_settings_text(
        0,
        sampling=sampling,
        nuts=nuts,
        irl_features=ex.GRID_BAYESIAN_IRL_FEATURES,
        potts={**ex.GRID_POTTS},
    )


old = text({"num_chains": 2, "num_samples": 100, "num_warmup": 100})
new = text(dict(ex.GRID_NUTS_SAMPLING["full"]))
assert old != new


def tag(t):
    return hashlib.sha256(t.encode()).hexdigest()[:8]


path = out / "cells.csv"
with open(path, newline="") as f:
    reader = csv.DictReader(f)
    fields = reader.fieldnames
    rows = list(reader)
assert all(r["settings"] == old for r in rows)
kept = [dict(r, settings=new) for r in rows if r["method"] != "bayesian_irl"]
print(len(rows), "->", len(kept))
with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=fields, lineterminator="\r\n")
    w.writeheader()
    w.writerows(kept)
for p in sorted((out / "cells").glob(f"*-{tag(old)}.png")):
    if p.name.startswith("bayesian_irl-"):
        p.unlink()
        print("removed", p.name)
    else:
        p.rename(p.with_name(p.name.replace(tag(old), tag(new))))
        print("renamed", p.name)
print(old)
print(new)
