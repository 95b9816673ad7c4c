"""A ``struct`` per PDO, derived from the mapping canopen read back from the device: the per-tick encoder and decoder.

canopen's ``PdoVariable.raw`` encodes one value at a time (with logging and a name lookup
per call: ~15 us). The tick path packs a whole PDO in one ``struct`` call instead, with the
layout taken from canopen's ``PdoMap`` (each variable's offset, length and data type as the
device reports them), never written by hand: a mapping that is not byte-packed is refused.
"""

from __future__ import annotations

import struct


class PdoLayoutError(ValueError):
    """A PDO whose variables are not byte-aligned and contiguous (bit-packed mappings are not supported)."""


def pdo_struct(pdo_map) -> struct.Struct:
    """The little-endian ``struct`` of ``pdo_map``'s variables, in mapping order."""
    fmt, off = "<", 0
    for v in pdo_map.map:
        if v.offset != off or v.length % 8 or v.length != len(v.od):
            raise PdoLayoutError(f"{pdo_map.name}: {v.name} at bit {v.offset} ({v.length} bits) is not byte-packed")
        fmt += v.od.STRUCT_TYPES[v.od.data_type].format.lstrip("<")
        off += v.length
    s = struct.Struct(fmt)
    if s.size != len(pdo_map.data):
        raise PdoLayoutError(f"{pdo_map.name}: {s.size} bytes of variables in a {len(pdo_map.data)}-byte PDO")
    return s
