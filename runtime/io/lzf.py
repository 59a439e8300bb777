"""LZF decompression (the codec of PCL's ``binary_compressed`` PCD data), in plain Python.

The format (liblzf): a control byte ``c``; ``c < 32``: ``c + 1`` literal bytes follow; else a
back reference of length ``(c >> 5) + 2`` (``7`` means: add the next byte) at distance
``((c & 31) << 8) + next byte + 1`` before the output's end. The C extension ``lzf``
(python-lzf) is used when it is installed; this decoder is the fallback, and checks every bound
so a damaged stream is refused, never read past.
"""

from __future__ import annotations

from ..errors import InputError


def _decompress_py(src: bytes, size: int, where: str) -> bytes:
    out = bytearray(size)
    i = o = 0
    n = len(src)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:
            length = ctrl + 1
            if i + length > n or o + length > size:
                raise InputError(f"{where}: the LZF data is damaged (a literal run passes the end)")
            out[o:o + length] = src[i:i + length]
            i += length
            o += length
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise InputError(f"{where}: the LZF data is damaged (cut inside a back reference)")
            length += src[i]
            i += 1
        if i >= n:
            raise InputError(f"{where}: the LZF data is damaged (cut inside a back reference)")
        ref = o - ((ctrl & 0x1F) << 8) - src[i] - 1
        i += 1
        length += 2
        if ref < 0 or o + length > size:
            raise InputError(f"{where}: the LZF data is damaged (a back reference outside the output)")
        if ref + length <= o:
            out[o:o + length] = out[ref:ref + length]
        else:  # an overlapping copy repeats the last bytes
            for k in range(length):
                out[o + k] = out[ref + k]
        o += length
    if o != size:
        raise InputError(f"{where}: the LZF data decompresses to {o} bytes, the header says {size}")
    return bytes(out)


def decompress(src: bytes, size: int, where: str) -> bytes:
    """``src`` decompressed to exactly ``size`` bytes; ``InputError`` naming ``where`` otherwise."""
    try:
        import lzf  # python-lzf, optional (the formats extra)
    except ImportError:
        return _decompress_py(src, size, where)
    try:
        out = lzf.decompress(bytes(src), size) if size else b""
    except ValueError:
        out = None
    if out is None or len(out) != size:
        raise InputError(f"{where}: the LZF data does not decompress to the {size} bytes the header says")
    return out


__all__ = ["decompress"]
