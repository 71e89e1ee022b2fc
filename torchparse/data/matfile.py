"""A small reader for MATLAB level-5 MAT files (the format of ``save -v6`` and ``-v7``).

Only what data sets need: numeric, logical and char arrays, cell arrays, structs and sparse
matrices (as dense arrays). Compressed (``miCOMPRESSED``, zlib) variables, both byte orders and
the small data element format are handled. MAT v4 files and v7.3 files (which are HDF5) are
refused with a :class:`ValueError` that says so.

Conversions:

- numeric and logical arrays: :class:`numpy.ndarray` with MATLAB's shape (at least 2-D, a
  scalar is ``(1, 1)``) and dtype of the MATLAB class (``double`` -> float64, ``logical`` ->
  bool, complex -> complex), element ``[i, j, k]`` being MATLAB's ``(i+1, j+1, k+1)``;
- char arrays: :class:`str` for a single row (or empty), a list of row strings for a 2-D
  char matrix with several rows;
- cell arrays: a flat list for a vector (or empty) cell, nested lists (``c[i][j]``) otherwise;
- structs: a dict of fields for a 1x1 struct, lists of dicts (as for cells) for struct arrays.
"""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np

__all__ = ["load_mat"]

# Data types of data elements.
_MI_INT8, _MI_UINT8, _MI_INT16, _MI_UINT16, _MI_INT32, _MI_UINT32 = 1, 2, 3, 4, 5, 6
_MI_SINGLE, _MI_DOUBLE, _MI_INT64, _MI_UINT64 = 7, 9, 12, 13
_MI_MATRIX, _MI_COMPRESSED, _MI_UTF8, _MI_UTF16, _MI_UTF32 = 14, 15, 16, 17, 18

_MI_DTYPES = {
    _MI_INT8: "i1", _MI_UINT8: "u1", _MI_INT16: "i2", _MI_UINT16: "u2", _MI_INT32: "i4",
    _MI_UINT32: "u4", _MI_SINGLE: "f4", _MI_DOUBLE: "f8", _MI_INT64: "i8", _MI_UINT64: "u8",
}  # fmt: skip

# Array classes of miMATRIX elements.
_MX_CELL, _MX_STRUCT, _MX_OBJECT, _MX_CHAR, _MX_SPARSE = 1, 2, 3, 4, 5
_MX_DTYPES = {
    6: np.float64, 7: np.float32, 8: np.int8, 9: np.uint8, 10: np.int16,
    11: np.uint16, 12: np.int32, 13: np.uint32, 14: np.int64, 15: np.uint64,
}  # fmt: skip
_MX_NAMES = {3: "object", 16: "function handle", 17: "opaque (e.g. string, table or classdef object)"}

_FLAG_COMPLEX, _FLAG_LOGICAL = 0x08, 0x02
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def load_mat(path: str | os.PathLike) -> dict[str, object]:
    """Read the variables of a MATLAB level-5 MAT file.

    Args:
        path: the ``.mat`` file.

    Returns:
        ``{name: value}`` in file order; see the module docstring for the conversions.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: if the file is not a level-5 MAT file (v7.3/HDF5 and v4 files included), is
            truncated or corrupt, or holds content this reader does not support (objects).

    Examples:
        >>> import pathlib, tempfile
        >>> from torchparse.data import load_mat
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = pathlib.Path(d, "new.mat").write_bytes(b"MATLAB 7.3 MAT-file".ljust(128))  # a v7.3 header
        ...     load_mat(pathlib.Path(d, "new.mat"))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: ...new.mat: this is a MATLAB v7.3 MAT file, which is HDF5; only level-5 MAT files (v5/v6/v7) ...
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"MAT file not found: {path}")
    with open(path, "rb") as f:
        data = f.read()
    try:
        return _Reader(data).read_file()
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


class _Reader:
    def __init__(self, data: bytes) -> None:
        self.data = data
        self.endian = "<"

    def read_file(self) -> dict[str, object]:
        """Every variable of the file by name."""
        data = self.data
        if data[:10] == b"MATLAB 7.3" or data[512:520] == _HDF5_SIGNATURE:
            raise ValueError(
                "this is a MATLAB v7.3 MAT file, which is HDF5; only level-5 MAT files (v5/v6/v7) are "
                "supported: re-save it in MATLAB with save(..., '-v7') or read it with an HDF5 library"
            )
        if len(data) < 128:
            raise ValueError(f"too short for a level-5 MAT file ({len(data)} bytes, the header alone is 128)")
        if not data.startswith(b"MATLAB"):
            raise ValueError(
                "no 'MATLAB' text header: not a level-5 MAT file (MAT v4 files are not supported; "
                "re-save with save(..., '-v7'))"
            )
        indicator = data[126:128]
        if indicator == b"IM":
            self.endian = "<"
        elif indicator == b"MI":
            self.endian = ">"
        else:
            raise ValueError(f"bad endian indicator {indicator!r} at byte 126 (expected b'IM' or b'MI')")
        (version,) = struct.unpack(self.endian + "H", data[124:126])
        if version != 0x0100:
            raise ValueError(f"unsupported MAT file version 0x{version:04x} (level 5 is 0x0100)")
        (subsys_offset,) = struct.unpack(self.endian + "Q", data[116:124])
        if subsys_offset in (0x2020202020202020, 0):
            subsys_offset = 0

        out: dict[str, object] = {}
        pos = 128
        while pos + 8 <= len(data):
            mtype, body, next_pos = self._tag(data, pos, top_level=True)
            if subsys_offset and pos == subsys_offset:
                pos = next_pos  # MATLAB's internal subsystem data (for objects), not a variable
                continue
            if mtype == _MI_COMPRESSED:
                try:
                    body = zlib.decompress(body)
                except zlib.error as e:
                    raise ValueError(f"corrupt compressed element at byte {pos}: {e}") from None
                if len(body) < 8:
                    raise ValueError(f"compressed element at byte {pos} holds no data element")
                mtype, body, _ = self._tag(body, 0)
            if mtype != _MI_MATRIX:
                raise ValueError(f"unexpected top-level data type {mtype} at byte {pos} (expected miMATRIX)")
            name, value = self._matrix(body)
            out[name] = value
            pos = next_pos
        return out

    def _tag(self, buf: bytes, pos: int, top_level: bool = False) -> tuple[int, bytes, int]:
        """Parse the data element at ``pos``: (data type, its data bytes, position of the next one)."""
        if pos + 8 > len(buf):
            raise ValueError(f"truncated data element tag at byte {pos}")
        (first,) = struct.unpack_from(self.endian + "I", buf, pos)
        small_bytes = first >> 16
        if small_bytes:  # small data element format: type and size in 4 bytes, data in the next 4
            if small_bytes > 4:
                raise ValueError(f"bad small data element at byte {pos} ({small_bytes} bytes, at most 4)")
            return first & 0xFFFF, buf[pos + 4 : pos + 4 + small_bytes], pos + 8
        (nbytes,) = struct.unpack_from(self.endian + "I", buf, pos + 4)
        start, end = pos + 8, pos + 8 + nbytes
        if end > len(buf):
            raise ValueError(f"truncated data element at byte {pos}: needs {nbytes} bytes, {len(buf) - start} left")
        # Data are padded to 8 bytes, except compressed elements (whose size is exact).
        next_pos = end if first == _MI_COMPRESSED and top_level else start + (nbytes + 7) // 8 * 8
        return first, buf[start:end], min(next_pos, len(buf)) if top_level else next_pos

    def _elements(self, buf: bytes):
        pos = 0
        while pos + 8 <= len(buf):
            mtype, body, pos = self._tag(buf, pos)
            yield mtype, body

    def _numeric(self, mtype: int, body: bytes) -> np.ndarray:
        if mtype not in _MI_DTYPES:
            raise ValueError(f"unsupported numeric data type {mtype}")
        dtype = np.dtype(_MI_DTYPES[mtype]).newbyteorder(self.endian)
        if len(body) % dtype.itemsize:
            raise ValueError(f"{len(body)} bytes are not a whole number of {dtype.name} values")
        return np.frombuffer(body, dtype=dtype)

    def _matrix(self, buf: bytes) -> tuple[str, object]:
        """Parse the contents of an miMATRIX element: (array name, value)."""
        if not buf:  # an empty miMATRIX (e.g. an empty cell entry)
            return "", np.zeros((0, 0))
        elements = self._elements(buf)
        try:
            mtype, flags_body = next(elements)
            dtype, dims_body = next(elements)
            ntype, name_body = next(elements)
        except StopIteration:
            raise ValueError("miMATRIX element lacks array flags, dimensions or name") from None
        if mtype != _MI_UINT32 or len(flags_body) < 4:
            raise ValueError(f"bad array flags subelement (type {mtype}, {len(flags_body)} bytes)")
        flags_word = int(self._numeric(_MI_UINT32, flags_body[:4])[0])
        mx_class, flags = flags_word & 0xFF, (flags_word >> 8) & 0xFF
        dims = tuple(int(d) for d in self._numeric(dtype, dims_body))
        if len(dims) < 2 or min(dims) < 0:
            raise ValueError(f"bad dimensions {dims}")
        name = bytes(name_body).decode("ascii", errors="replace") if ntype in (_MI_INT8, _MI_UINT8) else ""
        try:
            value = self._value(mx_class, flags, dims, flags_body, elements)
        except StopIteration:
            raise ValueError(f"variable {name!r}: truncated array data") from None
        except ValueError as e:
            raise ValueError(f"variable {name!r}: {e}") from None
        return name, value

    def _value(self, mx_class: int, flags: int, dims: tuple[int, ...], flags_body: bytes, elements) -> object:
        count = int(np.prod(dims))
        if mx_class in _MX_DTYPES:
            out_dtype = np.bool_ if flags & _FLAG_LOGICAL else _MX_DTYPES[mx_class]
            real = self._numeric(*next(elements))
            if real.size != count:
                raise ValueError(f"{real.size} values for dimensions {dims}")
            if flags & _FLAG_COMPLEX:
                imag = self._numeric(*next(elements))
                if imag.size != count:
                    raise ValueError(f"{imag.size} imaginary values for dimensions {dims}")
                ctype = np.complex64 if out_dtype == np.float32 else np.complex128
                arr = real.astype(ctype) + 1j * imag.astype(ctype)
            else:
                arr = real.astype(out_dtype)
            return arr.reshape(dims, order="F")
        if mx_class == _MX_CHAR:
            return self._char(dims, *next(elements))
        if mx_class == _MX_CELL:
            cells = np.empty(count, dtype=object)
            for k in range(count):
                mtype, body = next(elements)
                if mtype != _MI_MATRIX:
                    raise ValueError(f"cell {k} is data type {mtype}, not miMATRIX")
                cells[k] = self._matrix(body)[1]
            return _as_lists(cells, dims)
        if mx_class == _MX_STRUCT:
            return self._struct(dims, count, elements)
        if mx_class == _MX_SPARSE:
            return self._sparse(flags, dims, flags_body, elements)
        what = _MX_NAMES.get(mx_class, f"array class {mx_class}")
        raise ValueError(f"unsupported MATLAB {what}: only numeric, logical, char, cell, struct and sparse arrays")

    def _char(self, dims: tuple[int, ...], mtype: int, body: bytes) -> str | list[str]:
        count = int(np.prod(dims))
        if mtype == _MI_UTF8:
            text = bytes(body).decode("utf-8")
        elif mtype == _MI_UTF16:
            text = bytes(body).decode("utf-16-le" if self.endian == "<" else "utf-16-be")
        elif mtype == _MI_UTF32:
            text = bytes(body).decode("utf-32-le" if self.endian == "<" else "utf-32-be")
        else:  # miUINT16 (UCS-2, what MATLAB writes), miUINT8/miINT8 in old files
            text = "".join(map(chr, self._numeric(mtype, body).astype(np.int64).tolist()))
        if len(text) != count:
            raise ValueError(f"{len(text)} characters for char dimensions {dims}")
        if count == 0:
            return ""
        if len(dims) != 2:
            raise ValueError(f"unsupported {len(dims)}-D char array {dims}")
        chars = np.array(list(text), dtype=object).reshape(dims, order="F")
        rows = ["".join(row) for row in chars]
        return rows[0] if len(rows) == 1 else rows

    def _struct(self, dims: tuple[int, ...], count: int, elements) -> object:
        ltype, len_body = next(elements)
        (name_len,) = self._numeric(ltype, len_body).tolist()
        _, names_body = next(elements)
        if name_len <= 0:
            names = []
        else:
            raw = bytes(names_body)
            names = [raw[i : i + name_len].split(b"\0", 1)[0].decode("ascii") for i in range(0, len(raw), name_len)]
        items = np.empty(count, dtype=object)
        for k in range(count):
            record = {}
            for field in names:
                mtype, body = next(elements)
                if mtype != _MI_MATRIX:
                    raise ValueError(f"struct field {field!r} is data type {mtype}, not miMATRIX")
                record[field] = self._matrix(body)[1]
            items[k] = record
        if count == 1:
            return items[0]
        return _as_lists(items, dims)

    def _sparse(self, flags: int, dims: tuple[int, ...], flags_body: bytes, elements) -> np.ndarray:
        if len(dims) != 2:
            raise ValueError(f"sparse array with dimensions {dims}")
        rows = self._numeric(*next(elements)).astype(np.int64)
        cols = self._numeric(*next(elements)).astype(np.int64)
        if cols.size != dims[1] + 1:
            raise ValueError(f"sparse column index has {cols.size} entries for {dims[1]} columns")
        nnz = int(cols[-1])
        values = self._numeric(*next(elements))[:nnz]
        if flags & _FLAG_COMPLEX:
            values = values + 1j * self._numeric(*next(elements))[:nnz]
        elif flags & _FLAG_LOGICAL:
            values = values.astype(bool)
        out = np.zeros(dims, dtype=np.float64 if values.dtype.kind not in "bc" else values.dtype)
        col_of = np.repeat(np.arange(dims[1]), np.diff(cols))
        out[rows[:nnz], col_of] = values
        return out


def _as_lists(items: np.ndarray, dims: tuple[int, ...]) -> list:
    """Column-major flat objects as a flat list (vectors) or nested lists (``out[i][j]``)."""
    if sum(d != 1 for d in dims) <= 1 or items.size == 0:
        return list(items)
    arr = items.reshape(dims, order="F")
    return arr.tolist()
