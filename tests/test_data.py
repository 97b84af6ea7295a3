"""fitting.load_impacts: each DataError names the file, the row (header = row 1) and the column."""

from __future__ import annotations

import numpy as np
import pytest

import fitting
import viscoimpact_jax as vi

HEADER = "radius_m,mass_kg,v_normal_mps,v_tangential_mps,restitution,contact_time_s"
GOOD = ["0.01,0.0326726,1.0,1.0,0.68,0.0056", "0.005,0.004,2.0,0.5,0.7,0.002"]


def write(tmp_path, text, name="impacts.csv", encoding="utf-8"):
    p = tmp_path / name
    p.write_bytes(text.encode(encoding))
    return p


def rows(*lines, header=HEADER):
    return "\n".join([header, *lines]) + "\n"


def test_good_file(tmp_path):
    imp = fitting.load_impacts(write(tmp_path, rows(*GOOD)))
    assert imp.n_rows == 2 and set(imp.observables) == {"restitution", "contact_time"}
    np.testing.assert_allclose(imp.spin, 0.0)


def test_semicolon_and_bom_and_density(tmp_path):
    text = rows(
        "0.01;7800;1.0;1.0;0.68;",
        "0.01;7800;2.0;0.0;;0.004",
        header="radius_m;density_kgm3;v_normal_mps;v_tangential_mps;restitution;contact_time_s",
    )
    imp = fitting.load_impacts(write(tmp_path, "\ufeff" + text))
    assert imp.mass[0] == pytest.approx(4 / 3 * np.pi * 0.01**3 * 7800)
    assert np.isnan(imp.observed["contact_time"][0]) and np.isnan(imp.observed["restitution"][1])


@pytest.mark.parametrize(
    "text,expected",
    [
        (
            rows(GOOD[0], header="radius_m,mass_kg,v_tangential_mps,restitution"),
            ["row 1", "v_normal_mps"],
        ),
        (
            rows(GOOD[0], header="radius_m,v_normal_mps,v_tangential_mps,restitution"),
            ["row 1", "mass_kg or density_kgm3"],
        ),
        (
            rows(GOOD[0], "0.01,abc,1.0,1.0,0.68,0.0056"),
            ["row 3", '"mass_kg"', "abc", "not a number"],
        ),
        (rows(GOOD[0], "0.01,0.03,nan,1.0,0.68,0.0056"), ["row 3", '"v_normal_mps"', "not finite"]),
        (rows("0.01,0.03,1.0,inf,0.68,0.0056"), ["row 2", '"v_tangential_mps"', "not finite"]),
        (rows(GOOD[0], GOOD[1], "-0.01,0.03,1.0,1.0,0.68,0.0056"), ["row 4", '"radius_m"', "> 0"]),
        (rows("0.01,0.0,1.0,1.0,0.68,0.0056"), ["row 2", '"mass_kg"', "> 0"]),
        (rows("0.01,0.03,-1.0,1.0,0.68,0.0056"), ["row 2", '"v_normal_mps"', "> 0"]),
        (rows(GOOD[0], "0.01,0.03,1.0,1.0,1.2,0.0056"), ["row 3", '"restitution"', "(0, 1]"]),
        (rows("0.01,0.03,1.0,1.0,0.0,0.0056"), ["row 2", '"restitution"', "(0, 1]"]),
        (rows("0.01,0.03,1.0,1.0,0.6,-0.001"), ["row 2", '"contact_time_s"', "> 0"]),
        (
            rows("0.01,0.03,1.0,1.0,0.6,0.001,0.7", header=HEADER + ",restitution"),
            ["row 1", 'duplicated column "restitution"'],
        ),
        ("", ["empty"]),
        (HEADER + "\n", ["no data rows"]),
        (rows("0.01,0.03,,1.0,0.6,0.001"), ["row 2", '"v_normal_mps"', "empty cell"]),
    ],
)
def test_data_errors_name_row_and_column(tmp_path, text, expected):
    path = write(tmp_path, text)
    with pytest.raises(fitting.DataError) as info:
        fitting.load_impacts(path)
    msg = str(info.value)
    assert str(path) in msg
    for e in expected:
        assert e in msg, (e, msg)


def test_schema_table_in_the_docs_matches_the_reader():
    """docs/csv.md lists every column of fitting._problem.data.SCHEMA with its unit, and nothing
    else."""
    import pathlib
    import re

    from fitting._problem.data import KNOWN_COLUMNS, SCHEMA

    text = (pathlib.Path(__file__).parents[1] / "docs" / "csv.md").read_text()
    documented = dict(re.findall(r"^\| `([a-z_0-9]+)` \| ([^|]+?) \|", text, flags=re.M))
    assert documented == SCHEMA
    assert set(SCHEMA) | {c for c in KNOWN_COLUMNS if c.endswith("_sigma")} == KNOWN_COLUMNS


def test_v_tangential_is_optional_in_both_readers(tmp_path):
    from fitting.cli.scenes import iter_scenes

    path = write(
        tmp_path, rows("0.01,0.03,1.0,0.7", header="radius_m,mass_kg,v_normal_mps,restitution")
    )
    assert fitting.load_impacts(path).v_tangential.tolist() == [0.0]
    assert [a["v_tangential"].tolist() for _, a in iter_scenes(path)] == [[0.0]]


@pytest.mark.parametrize("extra", [",9", ""])
def test_a_row_with_more_or_fewer_cells_than_the_header_is_named_in_both_readers(tmp_path, extra):
    """Too many cells used to end in pandas' traceback (exit 1); too few in the impacts reader used
    to read as empty cells."""
    from fitting.cli.scenes import iter_scenes

    short = GOOD[1].rsplit(",", 1)[0] if not extra else GOOD[1] + extra
    path = write(tmp_path, rows(GOOD[0], short))
    n = HEADER.count(",") + 1
    cells = n + 1 if extra else n - 1
    with pytest.raises(
        fitting.DataError, match=f"row 3: {cells} cells, but the header has {n} columns"
    ):
        fitting.load_impacts(path)
    if extra:
        with pytest.raises(
            fitting.DataError, match=f"row 3: {cells} cells, but the header has {n} columns"
        ):
            list(iter_scenes(path))


def test_rows_after_a_blank_line_keep_their_spreadsheet_numbers(tmp_path):
    """A blank line is skipped, and the rows after it are named by their own line: in the reader's
    errors and in the fit's row reports (fitting._problem.reach)."""
    from fitting._problem.reach import unreachable_rows

    path = write(tmp_path, rows(GOOD[0], "", GOOD[1].replace("2.0", "-2.0")))
    with pytest.raises(fitting.DataError, match='row 4, column "v_normal_mps"'):
        fitting.load_impacts(path)
    low = GOOD[1].replace("0.7", "0.01")  # below any restitution the closed form reaches
    imp = fitting.load_impacts(write(tmp_path, rows(GOOD[0], "", low), name="low.csv"))
    assert imp.csv_rows.tolist() == [2, 4]
    assert [r.row for r in unreachable_rows(imp, vi.ClosedForm())] == [4]
    assert imp.subset([1]).csv_rows.tolist() == [4]
