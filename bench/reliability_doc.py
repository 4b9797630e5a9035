"""Write the fault matrix's tables into docs/reliability.md, between its markers.

The page keeps its prose; each table lives between ``<!-- fault-matrix:NAME -->`` and
``<!-- /fault-matrix:NAME -->`` (NAME = ``sitl`` or ``fast``), replaced whole on each run.

    .venv/bin/python -m bench.reliability_doc --sitl-json /tmp/sitl.json   # re-render saved rows
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path

from swarmctl.telemetry.atomic import write_atomic

__all__ = ["DOC", "replace_block"]

DOC = Path(__file__).resolve().parent.parent / "docs" / "reliability.md"


def replace_block(text: str, name: str, body: str) -> str:
    """``text`` with the block ``name`` replaced by ``body``; ValueError if its markers are missing."""
    begin, end = f"<!-- fault-matrix:{name} -->", f"<!-- /fault-matrix:{name} -->"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.DOTALL)
    if not pattern.search(text):
        raise ValueError(f"no {begin} ... {end} block")
    return pattern.sub(lambda _: f"{begin}\n{body.rstrip()}\n{end}", text, count=1)


def write_block(name: str, body: str, doc: Path = DOC) -> None:
    """Replace one block of ``doc`` in place, atomically."""
    text = replace_block(doc.read_text(encoding="utf-8"), name, body)
    write_atomic(doc, text.encode("utf-8"))


def main(argv: Sequence[str] | None = None) -> int:
    from bench.fault_matrix import SitlOutcome, sitl_table

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sitl-json", type=Path, help="rows written by bench.fault_matrix --json")
    p.add_argument("--doc", type=Path, default=DOC)
    args = p.parse_args(argv)
    if args.sitl_json is None:
        p.error("nothing to write: give --sitl-json")
    try:
        rows = [SitlOutcome(**r) for r in json.loads(args.sitl_json.read_text(encoding="utf-8"))]
        write_block("sitl", sitl_table(rows), args.doc)
    except (OSError, ValueError, TypeError) as exc:
        print(f"reliability_doc: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(rows)} rows to {args.doc}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
