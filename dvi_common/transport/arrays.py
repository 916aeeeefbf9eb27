"""numpy arrays <-> ``dvi.Array`` (raw little-endian bytes + dtype name + shape, C order)."""

from __future__ import annotations

import numpy as np

from proto import dvi_pb2

from .errors import InvalidPayload, MalformedMessage

# Wire dtype name -> little-endian numpy dtype. A closed list: the decoder must know the item size
# before trusting the byte length, and object / string dtypes have no fixed-size wire form.
WIRE_DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in (
        "bool", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
        "float16", "float32", "float64", "complex64", "complex128",
    )
}
MAX_NDIM = 32  # numpy's own limit is 64; nothing of ours has more than 4


def array_to_proto(a: np.ndarray, out: dvi_pb2.Array) -> None:
    """Fill ``out`` from any array-like ``a`` (any shape; dtype must be one of WIRE_DTYPES)."""
    a = np.asarray(a)
    name = a.dtype.name
    if name not in WIRE_DTYPES:
        raise InvalidPayload(f"dtype {a.dtype} has no wire form (allowed: {', '.join(WIRE_DTYPES)})")
    if a.ndim > MAX_NDIM:
        raise InvalidPayload(f"{a.ndim} dimensions exceed the limit of {MAX_NDIM}")
    # astype(copy=False) is a no-op for little-endian input; tobytes() writes C order for any strides
    # (np.ascontiguousarray would turn a 0-d array into 1-d).
    a = a.astype(WIRE_DTYPES[name], copy=False)
    out.data = a.tobytes(order="C")
    out.dtype = name
    out.shape.extend(a.shape)


def array_from_proto(msg: dvi_pb2.Array, field: str) -> np.ndarray:
    """Validated, writable array from ``msg``; ``field`` names it in errors. Raises MalformedMessage."""
    dtype = WIRE_DTYPES.get(msg.dtype)
    if dtype is None:
        raise MalformedMessage(f"{field}: unknown dtype {msg.dtype[:40]!r}")
    shape = tuple(msg.shape)
    if len(shape) > MAX_NDIM:
        raise MalformedMessage(f"{field}: {len(shape)} dimensions exceed the limit of {MAX_NDIM}")
    if any(d < 0 for d in shape):
        raise MalformedMessage(f"{field}: negative dimension in shape {shape}")
    count = 1
    for d in shape:  # Python ints: no overflow, so a huge bogus shape cannot wrap to a small size
        count *= d
    if count * dtype.itemsize != len(msg.data):
        raise MalformedMessage(
            f"{field}: shape {shape} of {msg.dtype} needs {count * dtype.itemsize} bytes, got {len(msg.data)}"
        )
    a = np.frombuffer(msg.data, dtype=dtype).reshape(shape).copy()  # copy: callers may write to it
    if dtype.kind == "b" and a.size and a.view(np.uint8).max() > 1:
        raise MalformedMessage(f"{field}: bool array holds bytes other than 0 and 1")
    return a
