"""The speed baseline of fuse: parse every input line and write every fused record with orjson,
nothing else (what any tool reading these streams and writing that output must do at least).

bench_fuse times `parse_and_write` in its own process (CPU time); bench_startup runs this file
as a script in a fresh interpreter (wall clock, start-up included):
    python benchmarks/orjson_loop.py INPUT... FUSED OUT
It imports only sys and orjson, so the script's start-up is the interpreter's and orjson's.
"""

from __future__ import annotations

import sys

import orjson


def load_fused(fused) -> tuple[bytes, list]:
    """(header line, records) of a fused JSONL file: what the loop writes back."""
    with open(fused, "rb") as f:
        header = f.readline()
        return header, [orjson.loads(line) for line in f]


def parse_and_write(inputs, header: bytes, records: list, out) -> None:
    """Per fused record: one line of every input parsed, the record written and flushed."""
    files = [open(p, "rb") for p in inputs]
    try:
        with open(out, "wb") as o:
            o.write(header)
            for f in files:
                f.readline()
            for rec in records:
                for f in files:
                    line = f.readline()
                    if line:
                        orjson.loads(line)
                o.write(orjson.dumps(rec) + b"\n")
                o.flush()
    finally:
        for f in files:
            f.close()


if __name__ == "__main__":
    parse_and_write(sys.argv[1:-2], *load_fused(sys.argv[-2]), sys.argv[-1])
