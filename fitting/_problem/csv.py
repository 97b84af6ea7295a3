"""The one CSV reader of every subcommand: the header, then the rows in chunks of bounded size, each
row with its line number, all through Python's csv module (so that a line ends where csv says it
does: at \\n, \\r\\n or a lone \\r, never at U+2028 or another character that ``str.splitlines``
    would split on).

A file must be UTF-8 (with or without a byte-order mark); comma or semicolon delimited; blank lines
are skipped (and keep their numbers: "row N" is the line a spreadsheet shows). Every row must have
as many cells as the header. A cell of more than 131072 characters (csv's field limit) is refused.
Numbers are parsed strictly (``strict_floats``): ASCII digits, an optional sign, point and exponent;
no underscores, no other scripts' digits, no hexadecimal.
"""

from __future__ import annotations

import codecs
import csv
import io
import os
import re

import numpy as np

MAX_FIT_ROWS = (
    1_000_000  # rows of one fit: beyond, `fit` refuses the file (simulate streams any size)
)
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?", re.ASCII)
_NUMBER_CHARS = re.compile(r"[0-9eE+\-. \t]*", re.ASCII)
_LINE_END = re.compile(r"\r\n|\r|\n")
_NOT_TEXT = re.compile("[\x00\udc80-\udcff]")


class DataError(ValueError):
    """A problem with a CSV file; the message names the file, the row (header = row 1) and the
    column."""


def _fail(path, msg):
    raise DataError(f"{path}: {msg}")


def _first_line(path) -> tuple[str, int]:
    """The first non-blank line of the file, decoded, and its line number (lines end as csv's
    do)."""
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 20)
    except OSError as e:
        _fail(path, f"cannot read: {e.strerror}")
    text = codecs.getincrementaldecoder("utf-8-sig")(errors="replace").decode(head)
    for number, line in enumerate(_LINE_END.split(text), start=1):
        if line.strip():
            return line, number
    _fail(path, "the file is empty (expected a header row and at least one data row)")


def sniff(path) -> tuple[str, int]:
    """The delimiter (";" where the first non-blank line has more semicolons than commas, else ",")
    and that line's number (the header's)."""
    line, number = _first_line(path)
    return (";" if line.count(";") > line.count(",") else ","), number


class Rows:
    """The rows of a CSV after its header: ``header`` (stripped names), ``delimiter``, and iteration
    over (line number, cells) of every non-blank row, as csv reads them. DataError for a line that
    is not UTF-8, a cell over csv's limit, or a row whose cell count differs from the header's."""

    def __init__(self, path):
        self.path = os.fspath(path)
        self.delimiter, self.header_line = sniff(self.path)
        # undecodable bytes become lone surrogates, named with their row by ``_check_text`` (a
        # decoder reads ahead, so its own error would name a later row)
        self._file = open(self.path, encoding="utf-8-sig", newline="", errors="surrogateescape")
        self._reader = csv.reader(self._file, delimiter=self.delimiter, skipinitialspace=True)
        self.header = None
        for _, cells in self._rows():
            self.header = [h.strip() for h in cells]
            break

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _rows(self):
        while True:
            try:
                cells = next(self._reader)
            except StopIteration:
                return
            except csv.Error as e:
                _fail(self.path, f"row {self._reader.line_num}: not a CSV row ({e})")
            if cells and any(c.strip() for c in cells):
                self._check_text(self._reader.line_num, cells)
                yield self._reader.line_num, cells

    def _check_text(self, line, cells) -> None:
        """DataError for a row with bytes that are not UTF-8 (lone surrogates here) or a NUL
        character."""
        found = _NOT_TEXT.search("".join(cells))
        if found:
            what = "a NUL character" if found.group() == "\x00" else "bytes that are not UTF-8 text"
            _fail(self.path, f"row {line}: {what}")

    def __iter__(self):
        n = len(self.header)
        for line, cells in self._rows():
            if len(cells) != n:
                _fail(self.path, f"row {line}: {len(cells)} cells, but the header has {n} columns")
            yield line, cells

    def chunks(self, size: int):
        """(line numbers (k,), columns {name: (k,) str array}) per chunk of at most ``size``
        rows."""
        lines, rows = [], []
        for line, cells in self:
            lines.append(line)
            rows.append(cells)
            if len(rows) == size:
                yield self._columns(lines, rows)
                lines, rows = [], []
        if rows:
            yield self._columns(lines, rows)

    def _columns(self, lines, rows):
        table = np.array(rows, dtype=str)
        return np.asarray(lines), {h: table[:, j] for j, h in enumerate(self.header)}


def strict_floats(cells, empty):
    """(values, unparsed): the non-empty cells as floats (NaN where empty or not a number),
    strictly: a cell outside ``_NUMBER`` (or inf, nan) is unparsed. One vectorized conversion where
        every character is one a
    number may hold; else cell by cell, to find which."""
    values = np.full(cells.shape, np.nan)
    filled = cells[~empty]
    if _NUMBER_CHARS.fullmatch("".join(filled.tolist())):
        try:
            values[~empty] = filled.astype(np.float64)
            return values, np.zeros(cells.shape, bool)
        except ValueError:
            pass
    unparsed = np.zeros(cells.shape, bool)
    for i in np.flatnonzero(~empty):
        text = str(cells[i]).strip()
        if _NUMBER.fullmatch(text):
            values[i] = float(text)
        elif text.lower() in ("inf", "+inf", "-inf", "infinity", "+infinity", "-infinity", "nan"):
            values[i] = float(text)  # a number, but not a finite one: the caller's check names it
        else:
            unparsed[i] = True
    return values, unparsed


def count_rows(path) -> int:
    """The lines after the first of a file, counted in binary blocks without parsing (a progress
    bar's total and a fit's size check; blank lines count too)."""
    n, last = 0, b"\n"
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                n += block.count(b"\n") + block.count(b"\r") - block.count(b"\r\n")
                last = block[-1:]
    except OSError as e:
        _fail(path, f"cannot read: {e.strerror}")
    return max(n + (last not in (b"\n", b"\r")) - 1, 0)


def text_rows(text: str, delimiter: str):
    """csv's rows of an in-memory text (tests and small tables)."""
    return list(
        csv.reader(io.StringIO(text, newline=""), delimiter=delimiter, skipinitialspace=True)
    )
