"""The fault matrix's tables go between their markers in docs/reliability.md."""

from __future__ import annotations

import pytest

from bench.reliability_doc import DOC, replace_block


def test_a_block_is_replaced_whole_and_the_rest_kept() -> None:
    text = "intro\n<!-- fault-matrix:sitl -->\nold\nrows\n<!-- /fault-matrix:sitl -->\noutro\n"
    out = replace_block(text, "sitl", "| new |\n")
    assert out == "intro\n<!-- fault-matrix:sitl -->\n| new |\n<!-- /fault-matrix:sitl -->\noutro\n"
    assert replace_block(out, "sitl", "| new |\n") == out  # idempotent


def test_a_missing_block_is_refused() -> None:
    with pytest.raises(ValueError, match="fault-matrix:fast"):
        replace_block("no markers here", "fast", "x")


def test_the_page_has_both_blocks() -> None:
    text = DOC.read_text(encoding="utf-8")
    for name in ("sitl", "fast"):
        replace_block(text, name, "x")
