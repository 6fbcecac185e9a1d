"""Seeded mutation fuzzing through the CLI's entry point, in process.

A case is an argv for `kinfuse` plus the files it names, made from real kinfuse inputs and
outputs by one or more mutations (truncation, byte flips, odd numbers in number slots, wrong
shapes, odd headers, odd paths). Pass criteria per case (`check`): no exception but SystemExit
(a traceback is a bug to fix at its cause), exit status 0, 1 or 2, a time bound, and a failed
run leaves nothing under its output name and no temporary file beside it, and no numpy
RuntimeWarning (an overflow or an invalid value reaching stderr is a bug at its cause: a reader
that let an implausible value through).
"""

from __future__ import annotations

import os
import random
import re
import signal
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from typer.testing import CliRunner

from kinfuse.cli.app import app

runner = CliRunner()

ODD_NUMBERS = [b"1e308", b"-1e308", b"1e309", b"NaN", b"Infinity", b"-0.0", b"0", b"-1",
               b"99999999999999999999999999999", b"-9223372036854775809", b"18446744073709551616",
               b"1e15", b"-1e18", b"0.5", b'"12"', b'"1e3"', b"true", b"false", b"null",
               b"[]", b"{}", b"[1]", b'"x"', b"[[1,2]]", b"1" * 30]
ODD_TEXT = [b"", b"\xef\xbb\xbf", b"\xff\xfe", b"[/x]", b"[bold]", b"\x00", b"\n\n", b"{",
            b"}", b"[" * 300, b'{"a":' * 50, b"\xc3\x28", b"\"", b"\\u0000"]
NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


class Hang(BaseException):
    """A case ran past its time bound (raised by SIGPROF or SIGALRM, so that nothing catches
    it). The bound is on CPU time (ITIMER_PROF: an endless loop), with ten times as much wall
    time for a case that blocks (a FIFO nobody writes): on this shared machine at a load of 10 a
    4 s case took over 30 s of wall time, which is not a hang."""


def _alarm(signum, frame):
    raise Hang()


@dataclass
class Result:
    argv: list[str]
    exit_code: int | None
    output: str
    exception: BaseException | None
    seconds: float
    warnings: tuple[str, ...] = ()


def run(argv: list[str], time_bound_s: float = 20.0, input: bytes | None = None) -> Result:
    old = signal.signal(signal.SIGALRM, _alarm)
    old_prof = signal.signal(signal.SIGPROF, _alarm)
    signal.setitimer(signal.ITIMER_PROF, time_bound_s)
    signal.setitimer(signal.ITIMER_REAL, 10 * time_bound_s)
    t0 = time.monotonic()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            r = runner.invoke(app, argv, input=input, catch_exceptions=True)
        exc = r.exception if not isinstance(r.exception, SystemExit) else None
        seen = tuple(f"{w.category.__name__}: {w.message} at {Path(w.filename).name}:{w.lineno}"
                     for w in caught if issubclass(w.category, RuntimeWarning))
        return Result(argv, r.exit_code, r.output, exc, time.monotonic() - t0, seen)
    except Hang as e:
        return Result(argv, None, "", e, time.monotonic() - t0)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.setitimer(signal.ITIMER_PROF, 0)
        signal.signal(signal.SIGALRM, old)
        signal.signal(signal.SIGPROF, old_prof)


def check(result: Result, outputs: list[Path] = ()) -> list[str]:
    """What is wrong with a case's result (empty: it passed)."""
    bad = []
    if isinstance(result.exception, Hang):
        bad.append(f"hang ({result.seconds:.0f} s wall)")
    elif result.exception is not None:
        import traceback

        frames = traceback.extract_tb(result.exception.__traceback__)[-3:]
        where = " <- ".join(f"{Path(f.filename).name}:{f.lineno}" for f in reversed(frames))
        bad.append(f"traceback: {type(result.exception).__name__}: "
                   f"{str(result.exception)[:200]} at {where}")
    elif result.exit_code not in (0, 1, 2):
        bad.append(f"exit {result.exit_code}")
    if "Traceback" in result.output:
        bad.append("traceback text in output")
    bad += [f"warning: {w}" for w in dict.fromkeys(result.warnings)]
    outputs = [o for o in outputs if _usable(o)]
    if result.exit_code not in (0, None):
        for out in outputs:
            if out.is_file():
                bad.append(f"failed run left {out}")
    for out in outputs:
        if out.parent.is_dir():
            left = [p.name for p in out.parent.iterdir()
                    if p.name.startswith(f".{out.name}.") and p.name.endswith(".partial")]
            if left:
                bad.append(f"temporary files left: {left}")
    return bad


def _usable(path: Path) -> bool:
    try:
        path.exists()
        return True
    except OSError:  # a name too long to even look up: nothing can have been written there
        return False


# --- mutations -------------------------------------------------------------------------------

def truncate(rng: random.Random, data: bytes) -> bytes:
    return data[: rng.randrange(len(data) + 1)] if data else data


def flip_bytes(rng: random.Random, data: bytes) -> bytes:
    if not data:
        return data
    b = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        i = rng.randrange(len(b))
        b[i] = rng.randrange(256) if rng.random() < 0.5 else b[i] ^ (1 << rng.randrange(8))
    return bytes(b)


def flip_head(rng: random.Random, data: bytes) -> bytes:
    """Byte flips in the first 16 KB, where containers keep their headers (EBML Info, Tracks,
    Tags, Attachments; the MCAP header, schemas and channels)."""
    return flip_bytes(rng, data[:16384]) + data[16384:]


def odd_number(rng: random.Random, data: bytes) -> bytes:
    """Replace one to a few numbers (anywhere: timestamps, ids, coordinates, confidences,
    header fields) by an odd value."""
    spans = [m.span() for m in NUMBER.finditer(data[:200_000])]
    if not spans:
        return data
    out = data
    for start, end in sorted(rng.sample(spans, min(len(spans), rng.randint(1, 3))), reverse=True):
        out = out[:start] + rng.choice(ODD_NUMBERS) + out[end:]
    return out


def wrong_shape(rng: random.Random, data: bytes) -> bytes:
    """Drop or add an element in an array: a joint with 2 or 4 values, 31 joints, ragged."""
    opens = [m.start() for m in re.finditer(rb"\[", data[:200_000])]
    if not opens:
        return data
    i = rng.choice(opens)
    j = data.find(b",", i)
    k = data.find(b"]", i)
    if rng.random() < 0.5 and 0 < j < k:  # drop the first element
        return data[: i + 1] + data[j + 1:]
    return data[: i + 1] + rng.choice([b"99999,", b"[1,2,3],", b'"a",', b"null,"]) + data[i + 1:]


def odd_text(rng: random.Random, data: bytes) -> bytes:
    i = rng.randrange(len(data) + 1) if data and rng.random() < 0.7 else 0
    return data[:i] + rng.choice(ODD_TEXT) + data[i:]


def swap_lines(rng: random.Random, data: bytes) -> bytes:
    lines = data.split(b"\n")
    if len(lines) < 3:
        return data
    op = rng.randrange(3)
    i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
    if op == 0:
        lines[i], lines[j] = lines[j], lines[i]
    elif op == 1:
        lines.insert(i, lines[j])
    else:
        del lines[i]
    return b"\n".join(lines)


def odd_key(rng: random.Random, data: bytes) -> bytes:
    """Rename or drop a JSON key, or give it a value of the wrong kind."""
    keys = [m.span() for m in re.finditer(rb'"[A-Za-z_]+"\s*:', data[:200_000])]
    if not keys:
        return data
    start, end = rng.choice(keys)
    if rng.random() < 0.5:
        return data[:start] + b'"x_' + data[start + 1:]
    value_end = end
    depth = 0
    while value_end < len(data):  # the value's extent, roughly: to the next , or } at depth 0
        c = data[value_end:value_end + 1]
        if c in (b"[", b"{"):
            depth += 1
        elif c in (b"]", b"}"):
            if depth == 0:
                break
            depth -= 1
        elif c == b"," and depth == 0:
            break
        value_end += 1
    return data[:end] + rng.choice(ODD_NUMBERS + [b'"fused"', b'"bodies"', b'"../../etc/passwd"',
                                                  b'"/etc/passwd"']) + data[value_end:]


MUTATIONS: list[Callable[[random.Random, bytes], bytes]] = [
    truncate, flip_bytes, odd_number, wrong_shape, odd_text, swap_lines, odd_key]
TEXT_MUTATIONS = [odd_number, wrong_shape, odd_key, swap_lines, truncate, odd_text]


def mutate(rng: random.Random, data: bytes, binary: bool = False) -> bytes:
    pool = [truncate, flip_bytes, flip_head, flip_head, flip_head] if binary else MUTATIONS
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        data = rng.choice(pool)(rng, data)
    return data


def mutate_file(rng: random.Random, src: Path, dst: Path, binary: bool = False) -> Path:
    dst.write_bytes(mutate(rng, src.read_bytes(), binary))
    return dst


def odd_path(rng: random.Random, d: Path) -> str:
    """Output names a user might give by mistake."""
    return rng.choice([
        "", str(d) + "/", str(d), str(d / "missing" / "x.jsonl"), str(d / "[/x].jsonl"),
        str(d / "a.jsonl" / "b"), "/dev/null", str(d / "x.mcap"), str(d / "x.png"),
        str(d / ("n" * 300)), str(d / "\u00e9t\u00e9.jsonl"),
    ])


def odd_option_value(rng: random.Random) -> str:
    return rng.choice(["nan", "inf", "-inf", "-1", "0", "1e308", "1e-308", "abc", "", "[/x]",
                       "1,2", "nan,nan,nan,nan", "0,0,0,0", "1e308,1,1,1", "-5,1,1,1",
                       "sensor0=1e15", "sensor0=-1000000000000000000", "sensor0=", "=5",
                       "x" * 1000, "99999999999999999999999999"])


def clean_dir(d: Path) -> None:
    for p in d.iterdir():
        if p.is_dir() and not p.is_symlink():
            clean_dir(p)
            p.rmdir()
        else:
            p.unlink()


def environment_ok() -> None:
    os.environ.setdefault("COLUMNS", "200")
