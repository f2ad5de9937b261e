"""The result tables of ``docs/results.md`` agree with the committed files under docs/results.

Every result table in docs/results.md carries, just above it, an HTML comment (invisible on GitHub)
naming its source and how its cells map to that source::

    <!-- results: docs/results/subgoal-loop/results.csv
    rows: method = ddbnirl_t | ddbnirl_s | bnirl | maxent_irl
    col: num_demonstrations=2 -> error_all ± error_all_se / error_unvisited ± error_unvisited_se
    col: num_demonstrations=6 -> error_all ± error_all_se / error_unvisited ± error_unvisited_se
    -->

- ``results:`` the default CSV of the table (a path from the repository root);
- ``rows: KEY = v1 | v2 | ...`` the value of the CSV column KEY for each body row, in table order;
- ``col: [PATH] FILTERS -> FIELDS`` one line per column after the label column, in table order:
  optional ``[PATH]`` (another CSV for this column), ``KEY=VALUE`` filters, and the CSV columns
  whose values the cell prints, in the order it prints them (words between them, such as ``±``
  and ``/``, are for the reader and ignored); fields in parentheses are printed by some cells of
  the column only (all of them or none).

A cell is checked by taking the CSV row that matches its row's and its column's filters (there
must be exactly one), and comparing each decimal number printed in the cell (``0.907``,
``−0.031``; integers and the label column are not read) with the CSV value rounded to the
decimals printed. Bold and surrounding words (``0.29 (bimodal: 10 / 90 % 0.05 / 0.95)``) do not
matter; the count of decimal numbers must equal the count of fields.

A *result table* is any table in the README's results part (from the first ``### Results``
heading to the next ``## `` heading) with a decimal number in a body cell, and any table
anywhere with ``±`` in a body cell. Each needs a marker unless it is listed in ``EXEMPT`` with
the reason. Numbers quoted in prose are not checked; only tables are.
"""

import csv
import math
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "docs" / "results.md"

# Result tables that legitimately have no marker: (start of the section heading, index of the
# table within that section) -> why.
EXEMPT: dict = {}

_DECIMAL = re.compile(r"(?<![\w.])[-−]?\d+\.\d+(?![\w.])")
_MARKER = re.compile(r"<!--\s*results:(.*?)-->", re.S)


def _split_row(line):
    cells = line.strip().strip("|").split("|")
    return [cell.strip() for cell in cells]


def _tables(lines):
    """Yield (first line index, rows) for each markdown table; rows exclude the separator."""
    i = 0
    while i < len(lines):
        if (
            lines[i].startswith("|")
            and i + 1 < len(lines)
            and re.fullmatch(r"\|?(\s*:?-+:?\s*\|)+\s*:?-*:?\s*\|?\s*", lines[i + 1].strip())
        ):
            start = i
            rows = [_split_row(lines[i])]
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(_split_row(lines[i]))
                i += 1
            yield start, rows
        else:
            i += 1


def _parse_filters(text, where):
    filters = {}
    for token in text.split():
        if "=" not in token:
            raise ValueError(f"{where}: filter {token!r} is not KEY=VALUE")
        key, value = token.split("=", 1)
        filters[key] = value
    return filters


def _field_names(text):
    return re.findall(r"[A-Za-z_]\w*", text)


def _parse_marker(body, where):
    """The spec of one marker: source path, row key and values, and one (path, filters, fields,
    optional fields) per column."""
    lines = [line.strip() for line in body.strip().splitlines() if line.strip()]
    if not lines:
        raise ValueError(f"{where}: empty results marker")
    source = lines[0]
    row_key, row_values, columns = None, None, []
    for line in lines[1:]:
        if line.startswith("rows:"):
            key, _, values = line[len("rows:") :].partition("=")
            row_key = key.strip()
            row_values = [value.strip() for value in values.split("|")]
        elif line.startswith("col:"):
            rest = line[len("col:") :].strip()
            path = source
            if rest.startswith("["):
                path, _, rest = rest[1:].partition("]")
                path = path.strip()
            filters, arrow, fields = rest.partition("->")
            if not arrow:
                raise ValueError(f"{where}: column line {line!r} has no '->'")
            optional = " ".join(re.findall(r"\((.*?)\)", fields))
            columns.append(
                (
                    path,
                    _parse_filters(filters, where),
                    _field_names(re.sub(r"\(.*?\)", " ", fields)),
                    _field_names(optional),
                )
            )
        else:
            raise ValueError(f"{where}: marker line {line!r} is neither 'rows:' nor 'col:'")
    if not row_key or not row_values or not columns:
        raise ValueError(f"{where}: marker needs a 'rows:' line and at least one 'col:' line")
    return source, row_key, row_values, columns


def _same(csv_value, wanted):
    try:
        return math.isclose(float(csv_value), float(wanted))
    except ValueError:
        return csv_value == wanted


def _printed(value, decimals):
    text = f"{value:.{decimals}f}"
    return "0." + "0" * decimals if float(text) == 0 else text


def _marker_above(lines, start):
    """The body of the results marker right above line ``start`` (only blank lines between)."""
    end = start - 1
    while end >= 0 and not lines[end].strip():
        end -= 1
    if end < 0 or not lines[end].rstrip().endswith("-->"):
        return None
    begin = end
    while begin >= 0 and "<!--" not in lines[begin]:
        begin -= 1
    match = _MARKER.search("\n".join(lines[max(begin, 0) : end + 1]))
    return match.group(1) if match else None


def _check_cell(where, cell, csv_row, path, fields, optional):
    printed = _DECIMAL.findall(cell)
    if len(printed) == len(fields) + len(optional):
        fields = fields + optional
    if len(printed) != len(fields):
        return [f"{where}: cell '{cell}' prints {len(printed)} numbers, marker names {fields}"]
    errors = []
    for number, field in zip(printed, fields, strict=True):
        if field not in csv_row:
            errors.append(f"{where}: {path} has no column {field!r}")
            continue
        value = float(csv_row[field])
        decimals = len(number.split(".")[1])
        expected = "nan" if math.isnan(value) else _printed(value, decimals)
        if _printed(float(number.replace("−", "-")), decimals) != expected:
            errors.append(f"{where}: README {number}, {path} {field} = {value!r} ({expected})")
    return errors


def _check_table(name, rows, marker, root, read_csv):
    try:
        source, row_key, row_values, columns = _parse_marker(marker, name)
    except ValueError as error:
        return [str(error)]
    header, body = rows[0], rows[1:]
    if len(row_values) != len(body):
        return [f"{name}: marker names {len(row_values)} rows, the table has {len(body)}"]
    missing = sorted(p for p in {source} | {c[0] for c in columns} if not (root / p).is_file())
    if missing:
        return [f"{name}: source {path} does not exist" for path in missing]
    errors = []
    for row, row_value in zip(body, row_values, strict=True):
        label = row[0].replace("**", "")
        if len(row) != len(columns) + 1:
            errors.append(f"{name}, row '{label}': {len(row) - 1} cells, {len(columns)} in marker")
            continue
        for c, (path, filters, fields, optional) in enumerate(columns, start=1):
            column = header[c] if c < len(header) else f"column {c}"
            where = f"{name}, row '{label}', column '{column}'"
            wanted = {row_key: row_value, **filters}
            matches = [
                r
                for r in read_csv(path)
                if all(k in r and _same(r[k], v) for k, v in wanted.items())
            ]
            if len(matches) != 1:
                errors.append(f"{where}: {len(matches)} rows of {path} match {wanted} (need 1)")
                continue
            errors += _check_cell(where, row[c], matches[0], path, fields, optional)
    return errors


def check_readme(text, root=ROOT, exempt=EXEMPT):
    """All disagreements between README ``text`` and the result files under ``root``, and all
    result tables without a marker that ``exempt`` does not list, as messages."""
    lines = text.splitlines()
    headings = [(i, line.lstrip("#").strip()) for i, line in enumerate(lines) if line[:1] == "#"]
    first = next((i for i, _ in headings if lines[i].startswith("### Results")), len(lines))
    last = next((i for i, _ in headings if i > first and lines[i].startswith("## ")), len(lines))
    cache, errors, seen_exempt, table_index = {}, [], set(), {}

    def read_csv(path):
        if path not in cache:
            with open(root / path, newline="", encoding="utf-8") as f:
                cache[path] = list(csv.DictReader(f))
        return cache[path]

    for start, rows in _tables(lines):
        heading = next((h for i, h in reversed(headings) if i < start), "")
        index = table_index.get(heading, 0)
        table_index[heading] = index + 1
        name = f"table under '{heading}' (README line {start + 1})"
        marker = _marker_above(lines, start)
        if marker is not None:
            errors += _check_table(name, rows, marker, root, read_csv)
            continue
        body = rows[1:]
        has_decimal = any(_DECIMAL.search(cell) for row in body for cell in row[1:])
        has_pm = any("±" in cell for row in body for cell in row)
        if (first < start < last and has_decimal) or has_pm:
            key = next((k for k in exempt if heading.startswith(k[0]) and k[1] == index), None)
            if key is None:
                errors.append(f"{name}: a result table without a '<!-- results: ... -->' marker")
            seen_exempt.add(key)
    for key in exempt:
        if key not in seen_exempt:
            errors.append(f"EXEMPT entry {key} matches no marker-less result table; remove it")
    return errors


def _readme_text():
    return README.read_text(encoding="utf-8")


def test_readme_tables_match_their_result_files():
    errors = check_readme(_readme_text())
    assert not errors, "README result tables disagree with docs/results:\n" + "\n".join(errors)


def test_every_marker_is_used_by_a_table():
    text = _readme_text()
    assert _MARKER.search(text), "README has no results markers"
    # A marker must sit directly above a table, or it checks nothing.
    for match in _MARKER.finditer(text):
        after = text[match.end() :].lstrip("\n")
        line_no = text[: match.start()].count("\n") + 1
        assert after.startswith("|"), (
            f"README line {line_no}: results marker not directly above a table"
        )


def _first_marked_number(text):
    """Position and text of the first decimal number in the first body row of a marked table."""
    match = _MARKER.search(text)
    table_start = text.index("\n|", match.end()) + 1
    body_start = text.index("\n", text.index("\n", table_start) + 1) + 1
    body_line = text[body_start : text.index("\n", body_start)]
    first_value_cell = body_line.index("|", 1)
    number = _DECIMAL.search(body_line, first_value_cell)
    return body_start + number.start(), number.group()


def test_checker_sees_a_changed_number():
    text = _readme_text()
    position, number = _first_marked_number(text)
    last = int(number[-1])
    changed = number[:-1] + str((last + 1) % 10)
    errors = check_readme(text[:position] + changed + text[position + len(number) :])
    assert any(f"README {changed}," in e for e in errors), errors


def test_checker_sees_a_missing_marker():
    text = _readme_text()
    match = _MARKER.search(text)
    errors = check_readme(text[: match.start()] + text[match.end() :])
    assert any("without a '<!-- results: ... -->' marker" in e for e in errors), errors


@pytest.mark.parametrize(
    "cell, value, ok",
    [
        ("0.907", 0.9057, False),  # rounds to 0.906
        ("**0.906** (best)", 0.9057, True),  # bold and words do not count
        ("0.91", 0.9057, True),  # compared at the printed precision
        ("−0.031", -0.0312, True),  # a typographic minus
        ("0.031", -0.0312, False),  # the sign counts
        ("0.906 ± 0.001", 0.9057, False),  # two numbers printed, one field named
    ],
)
def test_printed_precision(cell, value, ok, tmp_path):
    (tmp_path / "r.csv").write_text(f"method,m\na,{value}\n")
    text = (
        "### Results: x\n\n<!-- results: r.csv\nrows: method = a\ncol: -> m\n-->\n\n"
        f"| method | m |\n|---|---|\n| a | {cell} |\n"
    )
    assert (not check_readme(text, root=tmp_path, exempt={})) == ok
