"""The speed floor of fuse: the least any tool must do that reads these body streams and writes
one line per instant, and nothing more.

It reads every line of every input file and parses it with orjson, and for every frame of the
first sensor writes one orjson line with that frame's timestamp and bodies, through a buffered
file (no flush per line: fuse does not flush per line either, kinfuse.io.output). It does not
read fuse's output, match, merge or round anything.

bench_fuse times `parse_and_write` in its own process (CPU time); bench_startup runs this file
as a script in a fresh interpreter, timed as a whole like the fuse command (wall clock,
interpreter start-up included):
    python benchmarks/orjson_loop.py INPUT... OUT
It imports only sys and orjson, so the script's start-up is the interpreter's and orjson's.
"""

from __future__ import annotations

import sys

import orjson


def parse_and_write(inputs, out) -> int:
    """Every line of every input parsed; per frame of inputs[0], {timestamp_usec, bodies}
    written. Returns the lines written (the header's included)."""
    files = [open(p, "rb") for p in inputs]
    written = 0
    try:
        with open(out, "wb") as o:
            header = orjson.loads(files[0].readline())
            o.write(orjson.dumps({"kinfuse": "floor", "sensor": header.get("sensor")}) + b"\n")
            written += 1
            for f in files[1:]:
                orjson.loads(f.readline())
            rest = files[1:]
            for line in files[0]:
                frame = orjson.loads(line)
                for f in rest:  # the other sensors' frames of about this instant
                    other = f.readline()
                    if other:
                        orjson.loads(other)
                o.write(orjson.dumps({"timestamp_usec": frame["timestamp_usec"],
                                      "bodies": frame["bodies"]}) + b"\n")
                written += 1
            for f in rest:  # whatever the other streams hold beyond the first's end
                for line in f:
                    orjson.loads(line)
    finally:
        for f in files:
            f.close()
    return written


if __name__ == "__main__":
    parse_and_write(sys.argv[1:-1], sys.argv[-1])
