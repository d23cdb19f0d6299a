"""The bulk exporters write what csv.writer and scipy.io.savemat write: the same text of every
number, the same MAT variables (byte for byte before compression)."""

from __future__ import annotations

import csv
import io
import struct

import numpy as np
import pytest
import scipy.io
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.csvtext import HexColumn, float_words, int_words, write_csv
from bench.matfile import _struct, write_mat
from protocol.scaling import encoder_fin_deg_array

RNG = np.random.default_rng(11)


def _texts(words: list[np.ndarray]) -> list[str]:
    matrix = np.concatenate(words, axis=1)
    rows = matrix.view(np.uint8).reshape(len(matrix), -1)
    return [bytes(row).replace(b"\0", b"").decode() for row in rows]


def _repr(values: np.ndarray) -> list[str]:
    return ["" if v != v else repr(v) for v in values.tolist()]


SPECIAL = np.array(
    [
        0.0, -0.0, np.inf, -np.inf, np.nan, 1e-4, 9.999999999999999e-05, 1e15, 1e16, 0.1,
        0.3, 1 / 3, 5e-324, 1.7976931348623157e308, 123456789012345.6, 999999999999999.9,
        2**52 + 0.5, 2**-5, 1.0, 0.5, 598373272815167.25, 71835661045152.875,
    ]
)  # fmt: skip


@pytest.mark.parametrize(
    "values",
    [
        SPECIAL,
        RNG.normal(0, 10, 20_000),
        10.0 ** RNG.uniform(-8, 17, 20_000) * RNG.choice([-1, 1], 20_000),
        (1_760_000_000_000_000_000 + np.cumsum(RNG.integers(1_900_000, 2_100_000, 20_000))) / 1e9,
        (40_000 + np.arange(20_000)) / 2000,
        RNG.integers(-32768, 32767, 20_000) * (80 / 65536),
        np.frombuffer(RNG.bytes(8 * 20_000), dtype="<f8"),
    ],
    ids=["special", "normal", "magnitudes", "host-times", "ticks", "load", "any-bits"],
)
def test_floats_are_written_as_repr(values: np.ndarray) -> None:
    assert _texts(float_words(values)) == _repr(values)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=50))
def test_any_float_is_written_as_repr(values: list[float]) -> None:
    array = np.array(values, dtype=np.float64)
    assert _texts(float_words(array)) == _repr(array)


@pytest.mark.parametrize(
    "values",
    [
        np.array([0, -1, 1, 9, 10, 9999, 10_000, -(2**63) + 1, 2**63 - 1, -(2**63)]),
        RNG.integers(-(2**62), 2**62, 5000),
        RNG.integers(-32768, 65535, 5000),  # from the table
        np.array([2**64 - 1, 0], dtype=np.uint64),
    ],
)
def test_ints_are_written_as_str(values: np.ndarray) -> None:
    assert _texts(int_words(values)) == [str(v) for v in values.tolist()]


def test_a_table_is_written_as_csv_writer_writes_it() -> None:
    n = 80_000  # several blocks
    columns = [
        (40_000 + np.arange(n)) / 2000,
        RNG.integers(-30_000, 30_000, n),
        np.where(RNG.random(n) < 0.01, np.nan, RNG.normal(0, 5, n)),
        RNG.integers(-(2**40), 2**40, n),
        # a few thousand values of 17 digits (formatted once per value)
        encoder_fin_deg_array(RNG.integers(-11_000, 11_000, n), 1024, 395.0, 1),
    ]
    lengths = RNG.integers(0, 7, n)
    starts = np.concatenate(([0], np.cumsum(lengths)[:-1]))
    data = RNG.bytes(int(lengths.sum()))
    for tail in (False, True):
        got = io.BytesIO()
        write_csv(
            got, b"a,b\r\n", [*columns, HexColumn(data, starts, lengths)] if tail else columns
        )
        want = io.StringIO()
        want.write("a,b\r\n")
        values = [
            ["" if isinstance(v, float) and v != v else v for v in c.tolist()] for c in columns
        ]
        if tail:
            spans = zip(starts.tolist(), lengths.tolist(), strict=True)
            values.append([data[s : s + k].hex() for s, k in spans])
        csv.writer(want).writerows(zip(*values, strict=True))
        assert got.getvalue() == want.getvalue().encode()


def _table(n: int) -> dict[str, object]:
    lengths = np.array([0, 1, 2, 3, 5, 30, 2, 600, 4, 1][:n])
    starts = np.concatenate(([0], np.cumsum(lengths)[:-1]))
    data = RNG.bytes(int(lengths.sum()))
    return {
        "t_s": RNG.random(n),
        "length": np.arange(n, dtype=np.int64),
        "data_hex": HexColumn(data, starts, lengths),
    }


def test_a_struct_of_columns_is_scipys_byte_for_byte() -> None:
    table = _table(10)
    out = io.BytesIO()
    plain = {k: np.asarray(v) for k, v in table.items()}
    scipy.io.savemat(
        out, {"link_raw_rx": plain}, do_compression=False, long_field_names=True, oned_as="column"
    )
    ours = b"".join(bytes(part) for part in _struct("link_raw_rx", table))
    assert ours == out.getvalue()[128:]


def test_a_mat_file_reads_back_as_scipys(tmp_path) -> None:
    content = {
        "big": _table(10),
        "one_row": _table(1),  # written by scipy itself
        "units": {"big": {"t_s": "s", "length": "byte"}},
        "note": "text",
    }
    ours, theirs = tmp_path / "ours.mat", tmp_path / "theirs.mat"
    with open(ours, "wb") as stream:
        write_mat(stream, content)
    plain = {
        name: {k: np.asarray(v) for k, v in value.items()}
        if name.endswith(("big", "row"))
        else value
        for name, value in content.items()
    }
    scipy.io.savemat(theirs, plain, do_compression=True, long_field_names=True, oned_as="column")
    a = scipy.io.loadmat(ours, simplify_cells=True)
    b = scipy.io.loadmat(theirs, simplify_cells=True)
    assert a.keys() == b.keys()
    for name in ("big", "one_row"):
        for field in ("t_s", "length"):
            np.testing.assert_array_equal(a[name][field], b[name][field])
        cells = [np.atleast_1d(a[name]["data_hex"]), np.atleast_1d(b[name]["data_hex"])]
        assert [[x if isinstance(x, str) else "" for x in c] for c in cells] == [
            [x if isinstance(x, str) else "" for x in cells[1]]
        ] * 2
    assert a["units"] == b["units"] and a["note"] == b["note"]
    with open(ours, "rb") as stream:
        assert stream.read(116).startswith(b"MATLAB 5.0 MAT-file")
        stream.seek(128)
        (kind,) = struct.unpack("<I", stream.read(4))
        assert kind == 15  # miCOMPRESSED
