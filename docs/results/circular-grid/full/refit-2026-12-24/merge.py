import csv
import shutil
from pathlib import Path

full = Path("/work/main/docs/results/circular-grid/full")
with open(full / "cells.csv", newline="") as f:
    r = csv.DictReader(f)
    fields = r.fieldnames
    rows = list(r)
settings = {x["settings"] for x in rows}
assert len(settings) == 1
new = []
for n in (1, 10, 100):
    d = Path(f"/tmp/prof/cgpart_{n}")
    with open(d / "cells.csv", newline="") as f:
        part = list(csv.DictReader(f))
    assert len(part) == 10 and {x["settings"] for x in part} == settings, (n, len(part))
    new += [{k: x.get(k, "") for k in fields} for x in part]
    for png in (d / "cells").glob("*.png"):
        shutil.copy(png, full / "cells" / png.name)
        print("copied", png.name)
with open(full / "cells.csv", "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=fields, lineterminator="\r\n")
    w.writeheader()
    w.writerows(rows + new)
print(len(rows), "+", len(new))
