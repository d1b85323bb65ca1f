"""Hypothesis strategies shared by the file fuzz tests."""

from __future__ import annotations

from hypothesis import strategies as st


def json_values(*leaves: st.SearchStrategy) -> st.SearchStrategy:
    """Small JSON-like values (nested lists and objects) whose leaves may also be drawn from ``leaves``."""
    leaf = st.none() | st.booleans() | st.integers(-10**20, 10**20) | st.floats() | st.text(max_size=6)
    for extra in leaves:
        leaf = leaf | extra
    return st.recursive(leaf, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                                          max_size=3), max_leaves=6)


@st.composite
def damaged_bytes(draw, raw: bytes) -> bytes:
    """``raw`` with 1 to 6 byte flips, truncations or insertions."""
    out = bytearray(raw)
    for _ in range(draw(st.integers(1, 6))):
        i = draw(st.integers(0, len(out) - 1))
        op = draw(st.integers(0, 2))
        if op == 0:
            out[i] ^= draw(st.integers(1, 255))
        elif op == 1:
            del out[i:]
            if not out:
                break
        else:
            out[i:i] = draw(st.binary(max_size=16))
    return bytes(out)
