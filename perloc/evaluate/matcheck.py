"""A structural check of MATLAB v5 ``.mat`` files, before scipy reads them.

``scipy.io.loadmat`` trusts the sizes written in a file: a few flipped bytes in a
``dbStruct`` file can make it read past its buffers and crash the process (a
segmentation fault, no exception), or raise any of a dozen exception types. This
module walks the file's element tree (MATLAB's "MAT-File Format", level 5) and
checks that every element lies inside its parent, that dimensions are
non-negative and that every array's data has the size its dimensions and type
need, so that what reaches scipy is at least well-formed.

Only the classes a ``dbStruct`` holds are accepted: numeric, logical and char
arrays, cells and structs. MAT v7.3 files (HDF5) are left to scipy (which refuses
them); v4 files cannot hold a struct.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

from perloc.errors import PerlocError

HEADER_BYTES = 128
MAX_DEPTH = 32  # cells and structs nested deeper than this are not a dbStruct
MAX_INFLATED = 1 << 30  # bytes a compressed variable may inflate to

# data types (miINT8 ...) and their item sizes; 0: not an array of numbers
_ITEM = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 9: 8, 12: 8, 13: 8, 16: 1, 17: 2, 18: 4}
MI_INT8, MI_INT32, MI_UINT32, MI_MATRIX, MI_COMPRESSED, MI_UTF8 = 1, 5, 6, 14, 15, 16
# array classes (mxCELL_CLASS ...)
CELL, STRUCT, CHAR = 1, 2, 4
NUMERIC = set(range(6, 16))


class MatFileError(PerlocError):
    """A ``.mat`` file whose structure is broken (truncated, inconsistent sizes)."""


class _Reader:
    def __init__(self, data: bytes | memoryview, order: str, depth: int = 0) -> None:
        self.data, self.order, self.depth = memoryview(data), order, depth

    def tag(self, pos: int, end: int) -> tuple[int, int, int, int]:
        """(type, size, start of data, end of the padded element) of the element at pos."""
        if pos + 8 > end:
            raise MatFileError(f"byte {pos}: an element tag runs past the end of its parent")
        first, second = struct.unpack_from(self.order + "II", self.data, pos)
        if first >> 16:  # small element: size and type in one word, data in the next
            size, kind = first >> 16, first & 0xFFFF
            if size > 4:
                raise MatFileError(f"byte {pos}: a small element of {size} bytes (at most 4)")
            return kind, size, pos + 4, pos + 8
        start = pos + 8
        stop = start + second
        padded = stop if first == MI_COMPRESSED else start + ((second + 7) // 8) * 8
        if stop > end:
            raise MatFileError(f"byte {pos}: an element of {second} bytes runs past the end "
                               f"of its parent (byte {end})")
        return first, second, start, min(padded, end)

    def element(self, pos: int, end: int, kind: int, what: str) -> tuple[int, int, int]:
        got, size, start, nxt = self.tag(pos, end)
        if got != kind:
            raise MatFileError(f"byte {pos}: {what}: data type {got}, expected {kind}")
        return size, start, nxt

    def matrix(self, pos: int, end: int) -> int:
        """Check the miMATRIX element at ``pos``; return where the next element starts."""
        kind, size, start, nxt = self.tag(pos, end)
        if kind != MI_MATRIX:
            raise MatFileError(f"byte {pos}: data type {kind} where an array (14) belongs")
        if size == 0:
            return nxt  # an empty array
        if self.depth >= MAX_DEPTH:
            raise MatFileError(f"byte {pos}: arrays nested deeper than {MAX_DEPTH}")
        inner = _Reader(self.data, self.order, self.depth + 1)
        inner.array(start, start + size)
        return nxt

    def array(self, pos: int, end: int) -> None:
        size, start, pos = self.element(pos, end, MI_UINT32, "array flags")
        if size != 8:
            raise MatFileError(f"byte {start}: array flags of {size} bytes (expected 8)")
        flags = struct.unpack_from(self.order + "I", self.data, start)[0]
        cls, complex_ = flags & 0xFF, bool(flags & 0x800)
        size, start, pos = self.element(pos, end, MI_INT32, "dimensions")
        if size < 8 or size % 4:
            raise MatFileError(f"byte {start}: dimensions of {size} bytes (2 or more int32)")
        dims = struct.unpack_from(f"{self.order}{size // 4}i", self.data, start)
        if min(dims) < 0:
            raise MatFileError(f"byte {start}: negative dimension in {list(dims)}")
        numel = 1
        for d in dims:
            numel *= d
        _, _, pos = self.element(pos, end, MI_INT8, "array name")
        if cls in NUMERIC or cls == CHAR:
            pos = self.numbers(pos, end, numel, cls == CHAR)
            if complex_:
                pos = self.numbers(pos, end, numel, False)
        elif cls == CELL:
            if numel * 8 > end - pos:
                raise MatFileError(f"byte {pos}: a cell of {numel} arrays in {end - pos} bytes")
            for _ in range(numel):
                pos = self.matrix(pos, end)
        elif cls == STRUCT:
            size, start, pos = self.element(pos, end, MI_INT32, "field name length")
            if size != 4:
                raise MatFileError(f"byte {start}: field name length of {size} bytes")
            length = struct.unpack_from(self.order + "i", self.data, start)[0]
            size, start, pos = self.element(pos, end, MI_INT8, "field names")
            if length <= 0 or size % length:
                raise MatFileError(f"byte {start}: {size} bytes of field names, {length} each")
            n_fields = size // length
            if numel * n_fields * 8 > end - pos:
                raise MatFileError(f"byte {pos}: a struct of {numel} x {n_fields} fields in "
                                   f"{end - pos} bytes")
            for _ in range(numel * n_fields):
                pos = self.matrix(pos, end)
        else:
            raise MatFileError(f"byte {pos}: array class {cls} (not numbers, text, cells or "
                               "structs)")

    def numbers(self, pos: int, end: int, numel: int, text: bool) -> int:
        kind, size, start, nxt = self.tag(pos, end)
        item = _ITEM.get(kind)
        if item is None:
            raise MatFileError(f"byte {pos}: data type {kind} where numbers belong")
        if text and kind == MI_UTF8:  # variable width: count the characters
            try:
                chars = len(bytes(self.data[start:start + size]).decode("utf-8"))
            except UnicodeDecodeError:
                raise MatFileError(f"byte {pos}: text that is not UTF-8") from None
            if chars != numel:
                raise MatFileError(f"byte {pos}: {chars} characters of text for {numel}")
            return nxt
        if size != numel * item:
            raise MatFileError(f"byte {pos}: {size} bytes of data for {numel} values of "
                               f"{item} bytes")
        return nxt


def check_mat(path: str | Path) -> None:
    """Raise :class:`MatFileError` (naming the file) unless ``path`` is a well-formed
    MAT v5 file, or a v7.3 (HDF5) one, which scipy reads or refuses by itself."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MatFileError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        check_mat_bytes(data)
    except MatFileError as exc:
        raise MatFileError(f"{path}: {exc}") from None


def check_mat_bytes(data: bytes) -> None:
    if len(data) < HEADER_BYTES:
        raise MatFileError(f"{len(data)} bytes, shorter than the 128-byte MAT header")
    if 0 in data[:4]:
        raise MatFileError("a MAT v4 file (or not a MAT file), which cannot hold a struct")
    endian = bytes(data[126:128])
    order = {b"IM": "<", b"MI": ">"}.get(endian)
    if order is None:
        raise MatFileError(f"endian mark {endian!r} at byte 126, expected 'IM' or 'MI'")
    version = struct.unpack_from(order + "H", data, 124)[0]
    if version == 0x0200:
        return  # v7.3: HDF5, not this format
    if version != 0x0100:
        raise MatFileError(f"MAT version {version:#06x} at byte 124 (expected 0x0100)")
    reader = _Reader(data, order)
    pos = HEADER_BYTES
    while pos < len(data):
        kind, size, start, nxt = reader.tag(pos, len(data))
        if kind == MI_COMPRESSED:
            inflate = zlib.decompressobj()
            try:
                inner = inflate.decompress(reader.data[start:start + size], MAX_INFLATED + 1)
            except zlib.error as exc:
                raise MatFileError(f"byte {pos}: compressed variable: {exc}") from None
            if len(inner) > MAX_INFLATED:
                raise MatFileError(f"byte {pos}: a compressed variable inflates to more than "
                                   f"{MAX_INFLATED >> 20} MB")
            _Reader(inner, order).matrix(0, len(inner))
        elif size == 0:
            raise MatFileError(f"byte {pos}: an empty variable")
        else:
            reader.matrix(pos, len(data))
        pos = nxt
