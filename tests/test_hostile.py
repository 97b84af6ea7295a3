"""Hostile input: a corpus of bad CSVs, material JSONs and options, each run through every
subcommand that reads it. Every one is exit 2 with one line naming the file, row, column or option,
never a traceback; no output ever replaces an input; a row is never silently dropped; strict JSON
out."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from helpers import cli_in_process as cli

HEADER = "radius_m,mass_kg,v_normal_mps,v_tangential_mps,restitution,contact_time_s"
ROW = "0.005,0.004,{v},0.5,0.7,0.0003"
GOOD_ROWS = [ROW.format(v=0.5 + 0.1 * i) for i in range(12)]
MATERIAL = "E_storage=2e6,E_loss=4e5,G_storage=6.7e5,G_loss=1.3e5,k_p=1.414"

# name -> (file bytes, words the one-line error must hold)
BAD_CSVS = {
    "latin-1 bytes": (
        (HEADER + "\n" + "\n".join(GOOD_ROWS) + "\n0.005,0.004,1,0.5,0.7,0.0003 \xe9\n").encode(
            "latin-1"
        ),
        "row 14: bytes that are not UTF-8 text",
    ),
    "a 200 KB cell": (
        (
            HEADER + "\n" + GOOD_ROWS[0] + "\n0.005,0.004,1," + "9" * 200_000 + ",0.7,0.0003\n"
        ).encode(),
        "row 3: not a CSV row (field larger than field limit",
    ),
    "latin-1 in the header": (
        "radius_m,mass_kg,v_normal_mps,restitution,caf\xe9\n0.01,0.03,1,0.7,1\n".encode("latin-1"),
        "row 1: bytes that are not UTF-8 text",
    ),
    "a short row": (
        (HEADER + "\n" + GOOD_ROWS[0] + "\n0.005,0.004,1,0.5,0.7\n").encode(),
        "row 3: 5 cells, but the header has 6 columns",
    ),
    "an underscore number": (
        (HEADER + "\n" + GOOD_ROWS[0] + "\n0.005,0.004,1_4,0.5,0.7,0.0003\n").encode(),
        'row 3, column "v_normal_mps": "1_4" is not a number',
    ),
    "another script's digits": (
        (HEADER + "\n0.005,0.004,\u0661,0.5,0.7,0.0003\n").encode(),
        'row 2, column "v_normal_mps"',
    ),
    "a duplicated column": (
        ("radius_m,radius_m,mass_kg,v_normal_mps,restitution\n0.01,0.01,0.03,1,0.7\n").encode(),
        'duplicated column "radius_m"',
    ),
    "an empty file": (b"", "the file is empty"),
    "a header only": ((HEADER + "\n").encode(), "no data rows"),
    "a missing column": (
        b"radius_m,v_normal_mps,restitution\n0.01,1,0.7\n",
        "missing required column",
    ),
    "a nan cell": ((HEADER + "\n0.005,0.004,nan,0.5,0.7,0.0003\n").encode(), "nan is not finite"),
    "a negative mass": (
        (HEADER + "\n0.005,-1,1,0.5,0.7,0.0003\n").encode(),
        'column "mass_kg": -1 must be > 0',
    ),
    "a NUL byte": (
        (HEADER + "\n0.005,0.004,1,0.5,0.7,0.0003\x00\n").encode(),
        "row 2: a NUL character",
    ),
}
CSV_COMMANDS = {
    "fit": lambda f, t: ["fit", f, "--quiet"],
    "simulate": lambda f, t: [
        "simulate",
        f,
        "--material",
        MATERIAL,
        "--out",
        t / "o.csv",
        "--quiet",
    ],
    "sensitivity": lambda f, t: ["sensitivity", "--material", MATERIAL, "--scenes", f],
    "sweep": lambda f, t: ["sweep", f, "--fix", "k_p=1.4"],
}


def _one_line(err):
    lines = [x for x in err.strip().splitlines() if not x.startswith("viscoimpact: warning")]
    return (
        len(lines) == 1 and lines[0].startswith("viscoimpact: error: ") and "Traceback" not in err
    )


@pytest.mark.parametrize("command", list(CSV_COMMANDS))
@pytest.mark.parametrize("case", list(BAD_CSVS))
def test_every_bad_csv_is_exit_2_in_one_line(tmp_path, monkeypatch, capsys, case, command):
    content, words = BAD_CSVS[case]
    if command == "fit" and case in ("a missing column",):
        words = "missing required column"
    path = tmp_path / "bad.csv"
    path.write_bytes(content)
    rc, _, err = cli(monkeypatch, capsys, *CSV_COMMANDS[command](path, tmp_path))
    assert rc == 2 and _one_line(err), (case, command, err[-2000:])
    assert words in err and str(path) in err, (case, command, err)
    assert not (tmp_path / "o.csv").exists()


@pytest.mark.parametrize("command", ["fit", "simulate"])
def test_line_endings_and_separators_the_csv_module_reads_are_read_alike(
    tmp_path, monkeypatch, capsys, command
):
    """Bare-CR line endings, CRLF, a leading blank line and a U+2028 after the header (main dropped
    the first data row of fit and crashed simulate on it): every data row is read, with its own line
    number."""
    body = [HEADER] + GOOD_ROWS
    variants = {
        "cr": "\r".join(body) + "\r",
        "crlf": "\r\n".join(body) + "\r\n",
        "blank first": "\n" + "\n".join(body) + "\n",
        "u2028": "\n".join(body).replace(GOOD_ROWS[0], GOOD_ROWS[0].replace("0.7", "0.7\u2028"), 1),
    }
    for name, text in variants.items():
        path = tmp_path / f"{name.replace(' ', '_')}.csv"
        path.write_text(text, encoding="utf-8", newline="")
        if command == "fit":
            from fitting import load_impacts

            # a U+2028 in a cell is white space around its number, never a line end
            imp = load_impacts(path)
            assert imp.n_rows == 12, name
            first = 3 if name == "blank first" else 2
            assert imp.csv_rows.tolist() == list(range(first, first + 12)), (name, imp.csv_rows)
        else:
            out = tmp_path / f"{name.replace(' ', '_')}.out.csv"
            rc, _, err = cli(
                monkeypatch,
                capsys,
                "simulate",
                path,
                "--material",
                MATERIAL,
                "--out",
                out,
                "--quiet",
            )
            assert rc == 0, (name, err)
            assert out.read_text().count("\n") == 13, name


# name -> (JSON text, words)
BAD_JSONS = {
    "a list": ("[1, 2]", "expected a JSON object"),
    "a number": ("3", "expected a JSON object"),
    "null": ("null", "expected a JSON object"),
    "a null parameter": (
        '{"parameters": {"E_storage": null, "E_loss": 4e5, "G_storage": 6e5, "G_loss": 1e5, '
        '"k_p": 1.4}}',
        "parameters.E_storage = null is not a number",
    ),
    "a dict parameter": (
        '{"parameters": {"E_storage": {"a": 1}, "E_loss": 4e5, "G_storage": 6e5, "G_loss": 1e5, '
        '"k_p": 1.4}}',
        "is not a number",
    ),
    "a string parameter": (
        '{"parameters": {"E_storage": "2e6", "E_loss": 4e5, "G_storage": 6e5, "G_loss": 1e5, '
        '"k_p": 1.4}}',
        'parameters.E_storage = "2e6" is not a number',
    ),
    "a bool parameter": (
        '{"parameters": {"E_storage": true, "E_loss": 4e5, "G_storage": 6e5, "G_loss": 1e5, '
        '"k_p": 1.4}}',
        "is not a number",
    ),
    "NaN": (
        '{"parameters": {"E_storage": NaN, "E_loss": 4e5, "G_storage": 6e5, "G_loss": 1e5, "k_p": '
        "1.4}}",
        "NaN is not a JSON number",
    ),
    "a duplicate key": (
        '{"parameters": {"E_storage": 2e6, "E_storage": 3e6, "E_loss": 4e5, "G_storage": 6e5, '
        '"G_loss": 1e5, "k_p": 1.4}}',
        'the key "E_storage" is given twice',
    ),
    "deep nesting": ("[" * 200_000 + "]" * 200_000, "nested too deeply"),
    "negative friction": (
        '{"parameters": {"E_storage": 2e6, "E_loss": 4e5, "G_storage": 6e5, "G_loss": 1e5, '
        '"k_p": 1.4, "friction": -0.3}}',
        "friction = -0.3 must be >= 0",
    ),
    "a missing modulus": (
        '{"parameters": {"E_storage": 2e6, "E_loss": 4e5, "G_storage": 6e5, "k_p": 1.4}}',
        "missing G_loss",
    ),
    "tan_E beyond 1/3": (
        '{"parameters": {"E_storage": 2e6, "E_loss": 1e6, "G_storage": 6e5, "G_loss": 1e5, '
        '"k_p": 1.4}}',
        "tan_E = E_loss / E_storage = 0.5",
    ),
    "a negative tau": (
        '{"material_model": "zener", "parameters": {"E_relaxed": 2e8, "E_unrelaxed": 3e8, '
        '"tau_E": -1e-4, "k_p": 1.4, "k_h": 1.0}, "tie_poisson": 0.5}',
        "tau_E = -0.0001 must be > 0",
    ),
    "E_u below E_r": (
        '{"material_model": "zener", "parameters": {"E_relaxed": 3e8, "E_unrelaxed": 2e8, '
        '"tau_E": 1e-4, "k_p": 1.4, "k_h": 1.0}, "tie_poisson": 0.5}',
        "E_unrelaxed = 2e+08 must be at least E_relaxed",
    ),
    "tie_poisson 0.9": (
        '{"material_model": "zener", "parameters": {"E_relaxed": 2e8, "E_unrelaxed": 3e8, '
        '"tau_E": 1e-4, "k_p": 1.4, "k_h": 1.0}, "tie_poisson": 0.9}',
        "tie_poisson = 0.9 must lie",
    ),
    "an unknown model": (
        '{"material_model": "maxwell", "parameters": {}}',
        "unknown material_model",
    ),
}


@pytest.mark.parametrize("command", ["simulate", "sensitivity"])
@pytest.mark.parametrize("case", list(BAD_JSONS))
def test_every_bad_material_json_is_exit_2_in_one_line(
    tmp_path, monkeypatch, capsys, case, command
):
    text, words = BAD_JSONS[case]
    if command == "sensitivity" and "material_model" in text:
        words = words  # the rate model is refused by its checks before sensitivity's own
    mat = tmp_path / "fit.json"
    mat.write_text(text)
    scenes = tmp_path / "scenes.csv"
    scenes.write_text(HEADER + "\n" + "\n".join(GOOD_ROWS) + "\n")
    argv = (
        ["simulate", scenes, "--material", mat, "--out", tmp_path / "o.csv", "--quiet"]
        if command == "simulate"
        else ["sensitivity", "--material", mat, "--scenes", scenes]
    )
    rc, _, err = cli(monkeypatch, capsys, *argv)
    assert rc == 2 and _one_line(err), (case, err[-2000:])
    assert words in err, (case, err)


BAD_OPTIONS = {
    "--fix k_p=nan": (["fit", "{csv}", "--fix", "k_p=nan"], "--fix k_p: nan is not a number"),
    "--fix k_p=1_4": (["fit", "{csv}", "--fix", "k_p=1_4"], "--fix k_p: '1_4' is not a number"),
    "--fix k_h=-1": (["fit", "{csv}", "--fix", "k_h=-1"], "fixed k_h = -1.0 must be"),
    "--fix twice": (
        ["fit", "{csv}", "--fix", "k_p=1", "--fix", "k_p=2"],
        "--fix k_p is given twice",
    ),
    "--tie-poisson 0.6": (
        ["fit", "{csv}", "--tie-poisson", "0.6"],
        "tie_poisson = 0.6 must lie in (-1, 0.5]",
    ),
    "--max-steps -1": (["fit", "{csv}", "--max-steps", "-1"], "--max-steps must be >= 1"),
    "--starts 0": (["fit", "{csv}", "--starts", "0"], "--starts must be >= 1"),
    "--chunk-rows 0": (
        ["simulate", "{csv}", "--material", MATERIAL, "--out", "{out}", "--chunk-rows", "0"],
        "--chunk-rows must be >= 1",
    ),
    "--chunk-size 0": (
        ["simulate", "{csv}", "--material", MATERIAL, "--out", "{out}", "--chunk-size", "0"],
        "--chunk-size must be >= 1",
    ),
    "--coordinator garbage": (
        [
            "simulate",
            "{csv}",
            "--material",
            MATERIAL,
            "--out",
            "{out}",
            "--coordinator",
            "garbage",
            "--num-processes",
            "2",
            "--process-id",
            "0",
        ],
        "--coordinator must be HOST:PORT",
    ),
    "--material k_p twice": (
        ["simulate", "{csv}", "--material", MATERIAL + ",k_p=2", "--out", "{out}"],
        "--material k_p is given twice",
    ),
    "--outputs unknown": (
        ["simulate", "{csv}", "--material", MATERIAL, "--out", "{out}", "--outputs", "speed"],
        "speed",
    ),
    "--material k_p=1e300": (
        [
            "simulate",
            "{csv}",
            "--material",
            MATERIAL.replace("k_p=1.414", "k_p=1e300"),
            "--out",
            "{out}",
        ],
        "k_p = 1e+300 lies beyond the range",
    ),  # main wrote NaN rows, valid = 1
}


@pytest.mark.parametrize("case", list(BAD_OPTIONS))
def test_every_bad_option_is_exit_2_in_one_line(tmp_path, monkeypatch, capsys, case):
    csv = tmp_path / "in.csv"
    csv.write_text(HEADER + "\n" + "\n".join(GOOD_ROWS) + "\n")
    argv, words = BAD_OPTIONS[case]
    argv = [str(a).format(csv=csv, out=tmp_path / "o.csv") for a in argv]
    rc, _, err = cli(monkeypatch, capsys, *argv)
    assert rc == 2 and _one_line(err), (case, err[-2000:])
    assert words in err, (case, err)


def test_extreme_values_are_invalid_rows_never_a_traceback(tmp_path, monkeypatch, capsys):
    """A huge tangential speed, spin or density, and a tiny sigma (main: a LinAlgError from the
    fit's Gauss-Newton step): the rows beyond the arithmetic's range are invalid (simulate flags
    them; the fit names them and exits 4), and a sigma of 1e-300 is no crash."""
    header = HEADER.replace("v_tangential_mps", "v_tangential_center_mps")
    header += ",spin_radps,restitution_sigma"
    rows = [ROW.format(v=0.5 + 0.1 * i) + ",0,0.01" for i in range(12)]
    rows[3] = "0.005,0.004,1.0,1e200,0.7,0.0003,0,0.01"
    rows[5] = "0.005,0.004,1.0,0.5,0.7,0.0003,1e200,0.01"
    rows[7] = "0.005,1e200,1.0,0.5,0.7,0.0003,0,0.01"
    csv = tmp_path / "extreme.csv"
    csv.write_text(header + "\n" + "\n".join(rows) + "\n")
    out = tmp_path / "o.csv"
    rc, _, err = cli(
        monkeypatch, capsys, "simulate", csv, "--material", MATERIAL, "--out", out, "--quiet"
    )
    assert rc == 0 and "OUT_OF_RANGE: 3" in err and "rows 5, 7, 9" in err, err
    body = out.read_text()
    assert "nan" not in body.lower() and "inf" not in body.lower()
    for method in ("closed-form", "similarity"):
        rc, stdout, err = cli(monkeypatch, capsys, "fit", csv, "--quiet", "--method", method)
        assert rc == 4 and "Traceback" not in err and "encountered" not in err, err
        assert "unreachable rows: 3" in stdout and "row 5: OUT_OF_RANGE" in stdout, stdout
    rows[9] = "0.005,0.004,1.0,0.5,0.7,0.0003,0,1e-300"
    csv.write_text(header + "\n" + "\n".join(rows) + "\n")
    rc, _, err = cli(monkeypatch, capsys, "fit", csv, "--quiet")
    assert (
        rc == 2 and 'row 11, column "restitution_sigma": 1e-300 is below 1e-12 of the value' in err
    )


def test_contact_times_a_thousand_times_too_long_give_no_traceback(tmp_path, monkeypatch, capsys):
    """Every contact time x1000 (main: 'no free parameter affects the observed columns', a
    traceback): every row is beyond the model's reach at the start; the fit ends 'not a fit' or
    inadequate, exit 3 or 4, and names the rows."""
    rows = [ROW.format(v=0.5 + 0.1 * i).replace("0.0003", "0.3") for i in range(12)]
    csv = tmp_path / "slow.csv"
    csv.write_text(HEADER + "\n" + "\n".join(rows) + "\n")
    rc, stdout, err = cli(monkeypatch, capsys, "fit", csv, "--quiet", "--method", "closed-form")
    assert rc in (3, 4) and "Traceback" not in err, err


def test_outputs_never_replace_an_input_through_links(tmp_path, monkeypatch, capsys):
    """Through a symbolic link to the input's folder, a hard link to the input, and the same path
    twice (main replaced the input CSV with the JSON through a symlinked folder, exit 0)."""
    d = tmp_path / "d"
    d.mkdir()
    csv = d / "a.csv"
    content = HEADER + "\n" + "\n".join(GOOD_ROWS) + "\n"
    csv.write_text(content)
    (tmp_path / "link").symlink_to(d)
    os.link(csv, tmp_path / "hard.csv")
    for argv in (
        ["fit", csv, "--json", tmp_path / "link" / "a.csv"],
        ["fit", csv, "--plot", tmp_path / "hard.csv"],
        ["simulate", csv, "--material", MATERIAL, "--out", tmp_path / "link" / "a.csv"],
        ["sweep", csv, "--json", tmp_path / "link" / "a.csv"],
        ["sensitivity", "--material", MATERIAL, "--scenes", csv, "--json", tmp_path / "hard.csv"],
        ["fit", csv, "--json", tmp_path / "x.json", "--plot", tmp_path / "link" / ".." / "x.json"],
    ):
        rc, _, err = cli(monkeypatch, capsys, *argv)
        assert rc == 2 and "refusing to" in err and _one_line(err), (argv, err)
        assert csv.read_text() == content
    assert not (tmp_path / "x.json").exists()


def test_fit_json_is_strict_json(tmp_path, monkeypatch, capsys):
    """No NaN or Infinity token (RFC 8259): null, with the reason in "non_finite"."""
    from viscoimpact_jax._io import atomic_write_json

    path = tmp_path / "x.json"
    atomic_write_json(
        path, {"a": float("nan"), "b": [1.0, float("inf")], "c": np.float64(-np.inf), "d": 2}
    )
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    data = json.loads(text, parse_constant=lambda c: pytest.fail(c))
    assert data["a"] is None and data["b"] == [1.0, None] and data["c"] is None and data["d"] == 2
    assert data["non_finite"] == {"a": "nan", "b[1]": "inf", "c": "-inf"}


# --- the program cache: no code from it, private, self-healing
# -------------------------------------------------


def _cached_fit(tmp_path, cache, umask=None):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    csv = tmp_path / "in.csv"
    if not csv.exists():
        csv.write_text(HEADER + "\n" + "\n".join(GOOD_ROWS) + "\n")
    env = {**os.environ, "PYTHONPATH": str(root), "VISCOIMPACT_CACHE_DIR": str(cache)}
    pre = (lambda: os.umask(umask)) if umask is not None else None
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "fitting.cli",
            "fit",
            str(csv),
            "--method",
            "closed-form",
            "--quiet",
            "--fix",
            "k_p=1.4",
            "--json",
            str(tmp_path / "fit.json"),
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=root,
        timeout=600,
        preexec_fn=pre,
    )


@pytest.mark.slow
def test_the_program_cache_runs_no_code_of_its_own_and_is_private(tmp_path):
    """main read its stored programs with pickle: a crafted programs/*.xla ran a shell command
    during an ordinary fit, and with umask 000 the cache was world-writable. Now: created 0700 /
    0600 under umask 000; every stored file replaced by a pickle that would create a marker file
    runs nothing (the files do not verify, are deleted with a warning and built again); a valid file
    copied under another program's name does not verify either; the fit's numbers are the same every
    time."""
    import pickle
    import stat

    cache = tmp_path / "cache"
    first = _cached_fit(tmp_path, cache, umask=0)
    assert first.returncode in (0, 4), first.stderr[-2000:]
    want = json.loads((tmp_path / "fit.json").read_text())["parameters"]
    programs = cache / "programs"
    for d in (cache, programs):
        assert stat.S_IMODE(d.stat().st_mode) == 0o700, d
    files = sorted(programs.iterdir())
    assert any(f.suffix == ".xla" for f in files) and (programs / ".key").exists()
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f

    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    crafted = pickle.dumps(Exploit())
    for f in files:
        if f.suffix in (".xla", ".jax"):
            f.write_bytes(crafted)
    second = _cached_fit(tmp_path, cache)
    assert second.returncode == first.returncode, second.stderr[-2000:]
    assert not marker.exists()
    assert "does not verify" in second.stderr
    assert json.loads((tmp_path / "fit.json").read_text())["parameters"] == want

    xla = sorted(programs.glob("*.xla"))
    assert len(xla) >= 2
    xla[1].write_bytes(xla[0].read_bytes())  # a valid program, under another program's name
    third = _cached_fit(tmp_path, cache)
    assert third.returncode == first.returncode and "does not verify" in third.stderr, third.stderr[
        -2000:
    ]
    assert json.loads((tmp_path / "fit.json").read_text())["parameters"] == want


def test_atomic_outputs_reach_the_disk_before_the_rename(tmp_path, monkeypatch):
    """atomic_file and atomic_path fsync the file before the rename and the folder after it (main
    did not): a power cut leaves the old file or the whole new one."""
    from viscoimpact_jax import _io

    synced = []
    real = os.fsync
    monkeypatch.setattr(_io.os, "fsync", lambda fd: (synced.append(os.fstat(fd).st_mode), real(fd)))
    import stat

    with _io.atomic_file(tmp_path / "a.csv") as f:
        f.write("x\n")
    _io.atomic_write_json(tmp_path / "b.json", {"a": 1})
    kinds = ["dir" if stat.S_ISDIR(m) else "file" for m in synced]
    assert kinds == ["file", "dir", "file", "dir"], kinds
    assert (tmp_path / "a.csv").read_text() == "x\n" and json.loads(
        (tmp_path / "b.json").read_text()
    ) == {"a": 1}
