"""Array columns survive the Arrow encoding with their shapes, dtypes and nulls."""
import numpy as np
import pyarrow as pa
import pytest

from gem3d_bench.store.schema import Column, decode_array_column


def roundtrip(col, values):
    arr = col.encode(values)
    return decode_array_column(arr, col.arrow_field())


def test_fixed_roundtrip_is_one_block():
    rng = np.random.default_rng(0)
    vals = [rng.random((5, 3)).astype(np.float32) for _ in range(4)]
    out = roundtrip(Column("p", "float32", (5, 3)), vals)
    assert isinstance(out, np.ndarray) and out.shape == (4, 5, 3) and out.dtype == np.float32
    np.testing.assert_array_equal(out, np.stack(vals))


def test_variable_roundtrip_with_null():
    rng = np.random.default_rng(1)
    vals = [rng.random((n, 3)) for n in (3, 0, 7)] + [None]
    out = roundtrip(Column("v", "float64", (-1, 3)), vals)
    assert len(out) == 4 and out[3] is None
    for a, b in zip(vals[:3], out[:3]):
        assert b.shape == a.shape
        np.testing.assert_array_equal(a, b)


def test_fixed_with_null_rows():
    vals = [np.ones((2, 3), np.float32), None, np.full((2, 3), 2, np.float32)]
    out = roundtrip(Column("p", "float32", (2, 3)), vals)
    assert out[1] is None
    np.testing.assert_array_equal(out[2], vals[2])


def test_bits_roundtrip_matches_naive():
    rng = np.random.default_rng(2)
    vals = [rng.random((4, 13)) > 0.5 for _ in range(3)]
    col = Column("hit", "bits", (4, 13))
    arr = col.encode(vals)
    assert arr.type.list_size == 4 * 2  # 13 bits -> 2 bytes per row of 13
    out = decode_array_column(arr, col.arrow_field())
    assert out.dtype == bool
    np.testing.assert_array_equal(out, np.stack(vals))


def test_float16_and_shape_check():
    col = Column("d", "float16", (2, 2))
    out = roundtrip(col, [np.array([[1.5, 2], [3, 4]])])
    assert out.dtype == np.float16 and out[0, 0, 0] == 1.5
    with pytest.raises(AssertionError, match="expected"):
        col.encode([np.zeros((3, 2))])


def test_field_metadata_restores_shape():
    f = Column("x", "float32", (-1, 3)).arrow_field()
    assert f.metadata[b"gem3d.shape"] == b"[-1, 3]"
    assert pa.types.is_list(f.type)
