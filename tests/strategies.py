"""Hypothesis strategies shared by the decoder tests."""

from __future__ import annotations

from collections.abc import Sequence

from hypothesis import strategies as st


@st.composite
def mutated_bytes(
    draw: st.DrawFn, valid: Sequence[bytes], *, max_cut: int = 64, max_insert: int = 16, digits: bool = False
) -> bytes:
    """One of ``valid`` with 1–4 random edits: a byte replaced, a run deleted, bytes inserted, and with
    ``digits`` a byte replaced by a digit, space or newline (which keeps text headers parseable for longer,
    so the fuzzing reaches the checks behind them)."""
    operations = ["replace", "delete", "insert"] + (["digit"] if digits else [])
    data = bytearray(draw(st.sampled_from(list(valid))))
    for _ in range(draw(st.integers(1, 4))):
        position = draw(st.integers(0, len(data)))
        operation = draw(st.sampled_from(operations))
        if operation == "replace" and position < len(data):
            data[position] = draw(st.integers(0, 255))
        elif operation == "digit" and position < len(data):
            data[position] = draw(st.sampled_from(b"0123456789 \n"))
        elif operation == "delete":
            del data[position : position + draw(st.integers(1, max_cut))]
        else:
            data[position:position] = draw(st.binary(min_size=1, max_size=max_insert))
    return bytes(data)
