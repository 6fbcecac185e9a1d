"""What a user sees: wall clock of the real `kinfuse` command, start-up included.

- Start-up: `kinfuse --help`, `--version`, `fuse` of a 3-frame input and `inspect` of a 3-frame
  body stream, each against `python -c "import numpy, typer, orjson"` (interleaved, medians).
- First run after a fresh install: a new venv (`python -m venv`) whose site-packages holds a
  fresh copy of the kinfuse package (what a non-editable install puts there, no __pycache__)
  and a .pth to the shared environment's packages for the dependencies; HOME and
  XDG_CACHE_HOME point to empty folders (numba's user cache, matplotlib's, ~/.cache) and
  PYTHONPYCACHEPREFIX to an empty folder, so no bytecode cache of kinfuse or of any
  dependency is used: every module compiles from source, as after an install that kept no
  caches. The first `fuse` (and `inspect`) against the second, warm one, in the same venv.
  The OS file cache is not emptied (that needs root and says nothing about kinfuse).
- Files from another writer: a 2-sensor x 6-person crowd session (12 s; `make bench-full`:
  5 minutes too) re-written by Python's json.dumps (spaces after separators): wall clock of
  `kinfuse fuse` on it against the tight floor (benchmarks/orjson_loop.py: a fresh interpreter
  that parses every input line with orjson and writes one orjson line per frame of the first
  sensor through a buffered file) and against the same content in kinfuse's own layout; on
  every CPU and pinned to one (taskset), warm (medians after a warm-up round) and cold (each
  command's first run with an empty bytecode prefix). Peak RSS of `fuse` on 1 minute vs
  5 minutes (full).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson

from benchmarks.run import quick_size

ROOT = Path(__file__).resolve().parent.parent
BASELINE = [sys.executable, "-c", "import numpy, typer, orjson"]
STARTUP_TARGETS = {"--help": 2.0, "--version": 2.0, "fuse, 3 frames": 3.0,
                   "inspect, 3-frame body stream": 3.0}

LOOP = ROOT / "benchmarks" / "orjson_loop.py"  # the tight floor: parse every line, write a line a frame


_PYCACHE = {"dir": None}  # where the warm runs keep bytecode (set by run)


def _env() -> dict:
    """The environment of a warm run: this checkout first on the path, bytecode written and
    reused as on a user's machine (PYTHONDONTWRITEBYTECODE, which a test shell may set, is
    dropped), into a temporary prefix rather than the checkout."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    for k in ("KINFUSE_BENCH_FULL", "PYTHONDONTWRITEBYTECODE"):
        env.pop(k, None)
    if _PYCACHE["dir"]:
        env["PYTHONPYCACHEPREFIX"] = str(_PYCACHE["dir"])
    return env


def kinfuse(*args) -> list[str]:
    return [sys.executable, "-m", "kinfuse", *map(str, args)]


def wall(cmd: list[str], env: dict | None = None) -> tuple[float, float, float]:
    """(wall seconds, peak RSS MB, CPU seconds: user + system of the command and the processes
    it waited for) of one run of cmd; it must succeed."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env or _env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, cwd=tempfile.gettempdir())
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: {err.decode()[-2000:]}")
    return seconds, usage.ru_maxrss / 1024.0, usage.ru_utime + usage.ru_stime


def medians(cmds: dict[str, list[str]], repeats: int, env: dict | None = None,
            cpu: dict | None = None) -> dict:
    """Median wall seconds per command, the commands interleaved (the machine is shared); the
    median CPU seconds go into `cpu` if given (on a loaded machine the wall clock measures the
    neighbours too, CPU time mostly the command)."""
    got: dict[str, list[float]] = {k: [] for k in cmds}
    used: dict[str, list[float]] = {k: [] for k in cmds}
    for cmd in cmds.values():  # a warm-up round: file cache, caches of compiled code
        wall(cmd, env)
    for _ in range(repeats):
        for k, cmd in cmds.items():
            seconds, _, cpu_s = wall(cmd, env)
            got[k].append(seconds)
            used[k].append(cpu_s)
    if cpu is not None:
        cpu.update({k: float(np.median(v)) for k, v in used.items()})
    return {k: float(np.median(v)) for k, v in got.items()}


def record(out: Path, seconds: float, people: int, seed: int = 3) -> Path:
    subprocess.run(kinfuse("--quiet", "record", "--device", "sim", "--scene", "crowd",
                           "--sensors", 2, "--people", people, "--seconds", seconds,
                           "--seed", seed, "--no-depth", "--no-ir", "--out", out, "--force"),
                   env=_env(), check=True, capture_output=True)
    return out


def cut(session: Path, out: Path, start: int, frames: int) -> list[Path]:
    """Each sensor's body stream cut to its header and `frames` frames from `start`."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for p in sorted(session.glob("*.bodies.jsonl")):
        lines = p.read_bytes().splitlines(keepends=True)
        (out / p.name).write_bytes(b"".join(lines[:1] + lines[1 + start:1 + start + frames]))
        paths.append(out / p.name)
    return paths


def rewrite_json_dumps(paths: list[Path], out: Path) -> list[Path]:
    """The same streams as Python's json.dumps writes them (", " and ": " separators)."""
    out.mkdir(parents=True, exist_ok=True)
    done = []
    for p in paths:
        with open(p, "rb") as src, open(out / p.name, "w") as dst:
            for line in src:
                dst.write(json.dumps(orjson.loads(line)) + "\n")
        done.append(out / p.name)
    return done


def startup_rows(small: list[Path], extrinsics: Path, tmp: Path, repeats: int) -> list[dict]:
    cmds = {"python -c 'import numpy, typer, orjson'": BASELINE,
            "--help": kinfuse("--help"), "--version": kinfuse("--version"),
            "fuse, 3 frames": kinfuse("--quiet", "fuse", *small, "-e", extrinsics, "-o",
                                      tmp / "small.fused.jsonl"),
            "inspect, 3-frame body stream": kinfuse("inspect", small[0])}
    med = medians(cmds, repeats)
    base = med.pop("python -c 'import numpy, typer, orjson'")
    rows = [{"name": "start-up baseline: python -c 'import numpy, typer, orjson' (wall)",
             "value": round(base, 2), "unit": "s"}]
    for name, seconds in med.items():
        ratio = seconds / base
        target = STARTUP_TARGETS[name]
        rows.append({"name": f"kinfuse {name} (wall)", "value": round(seconds, 2), "unit": "s"})
        rows.append({"name": f"kinfuse {name} / baseline", "value": round(ratio, 2), "unit": "x",
                     "target": f"<= {target:g}", "ok": ratio <= target})
    rows[0]["note"] = (f"start-up: wall clock of the real command (python -m kinfuse ...) in a "
                       f"fresh process, median of {repeats} interleaved runs after one warm-up "
                       "round, against the baseline in the same rounds")
    return rows


IMPORTS = {  # what each start-up decision weighed (benchmarks/DECISIONS.md)
    "numpy": "import numpy",
    "numpy + scipy.optimize (linear_sum_assignment)": "import numpy, scipy.optimize",
    "numpy + kinfuse.fuse.assign (the fuse package; scipy only for a real choice)":
        "import numpy, kinfuse.fuse.assign",
    "numpy + scipy.spatial.transform (Rotation)": "import numpy, scipy.spatial.transform",
    "numpy + numba": "import numpy, numba",
    "numpy + simdjson": "import numpy, simdjson",
}


def import_rows(repeats: int) -> list[dict]:
    """Wall seconds of a fresh interpreter importing each candidate (absent ones skipped)."""
    import importlib.util

    cmds = {}
    for name, code in IMPORTS.items():
        modules = [m.strip() for m in code.removeprefix("import ").split(",")]
        if all(importlib.util.find_spec(m.split(".")[0]) for m in modules):
            cmds[name] = [sys.executable, "-c", code]
    med = medians(cmds, repeats)
    base = med["numpy"]
    return [{"name": f"import {name} (wall)", "value": round(v, 2), "unit": "s",
             **({"note": f"import {name}: {v - base:+.2f} s over numpy alone"}
                if name != "numpy" else {})} for name, v in med.items()]


def fresh_venv(tmp: Path, pip_bytecode: bool) -> tuple[list[str], dict]:
    """A new venv with a fresh copy of kinfuse and empty caches: (python -m kinfuse, env).

    pip_bytecode: as pip leaves an install (it compiles the installed modules' bytecode; the
    dependencies keep theirs); else no bytecode cache of anything (a private empty
    PYTHONPYCACHEPREFIX)."""
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig."
                                "get_paths()['purelib'])"], check=True, capture_output=True,
                               text=True).stdout.strip())
    shutil.copytree(ROOT / "kinfuse", site / "kinfuse",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    # the dependencies as this environment has them installed (their files, not their caches)
    (site / "shared_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    home = tmp / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "KINFUSE_BENCH_FULL", "PYTHONDONTWRITEBYTECODE")}
    env.update(HOME=str(home), XDG_CACHE_HOME=str(home / ".cache"))
    env.pop("NUMBA_CACHE_DIR", None)
    if pip_bytecode:
        subprocess.run([str(python), "-m", "compileall", "-q", str(site / "kinfuse")],
                       check=True, env=env)
    else:
        env["PYTHONPYCACHEPREFIX"] = str(tmp / "pycache")
    return [str(python), "-m", "kinfuse"], env


def fresh_install_rows(small: list[Path], extrinsics: Path, tmp: Path,
                       warm_repeats: int = 2) -> list[dict]:
    rows = []
    for kind, pip_bytecode in (("as pip installs it", True), ("no bytecode caches", False)):
        for name, args in (("fuse, 3 frames", ["--quiet", "fuse", *small, "-e", extrinsics,
                                                "-o", tmp / "fresh.fused.jsonl"]),
                           ("inspect, 3-frame body stream", ["inspect", small[0]])):
            where = tmp / f"{kind}-{name}".replace(" ", "_").replace(",", "")
            where.mkdir()
            cmd, env = fresh_venv(where, pip_bytecode)
            cmd = cmd + [str(a) for a in args]
            first = wall(cmd, env)[0]
            warm = float(np.median([wall(cmd, env)[0] for _ in range(warm_repeats)]))
            ratio = first / warm
            rows.append({"name": f"fresh install ({kind}): first {name} / warm", "value":
                         round(ratio, 2), "unit": "x", "target": "<= 2", "ok": ratio <= 2.0,
                         "note": f"fresh install ({kind}), {name}: first run {first:.2f} s, "
                                 f"warm (same venv, median of {warm_repeats}) {warm:.2f} s"})
    rows[0]["note"] += (
        ". A fresh install is a new venv (python -m venv) with a fresh copy of the kinfuse "
        "package and a .pth to this environment's installed dependencies; HOME and "
        "XDG_CACHE_HOME are empty folders (numba's user cache, matplotlib's, ~/.cache). 'as "
        "pip installs it': kinfuse's bytecode compiled as pip does at install, the "
        "dependencies' bytecode as pip compiled it; 'no bytecode caches': an empty "
        "PYTHONPYCACHEPREFIX, so every module of kinfuse and of its dependencies compiles "
        "from source on the first run. The OS file cache is warm.")
    return rows


def _cold_env(prefix: Path) -> dict:
    """A run's environment with its own empty bytecode prefix: every module it imports compiles
    from source (the first run after an install that kept no caches)."""
    return dict(_env(), PYTHONPYCACHEPREFIX=str(prefix))


def layout_rows(session: Path, tmp: Path, repeats: int, label: str) -> list[dict]:
    """fuse of json.dumps-written files against the tight orjson floor (benchmarks/orjson_loop.py)
    and against the same content in kinfuse's own layout; on every CPU and on one; cold and
    warm."""
    extrinsics = session / "truth" / "extrinsics.json"
    own = sorted(session.glob("*.bodies.jsonl"))
    dumps = rewrite_json_dumps(own, tmp / "dumps")

    def fuse(paths, out):
        return kinfuse("--quiet", "fuse", *paths, "-e", extrinsics, "-o", tmp / out)

    cmds = {"fuse": fuse(dumps, "dumps.fused.jsonl"), "own": fuse(own, "own.fused.jsonl"),
            "floor": [sys.executable, str(LOOP), *map(str, dumps), str(tmp / "floor.jsonl")]}
    cpus = sorted(os.sched_getaffinity(0))
    one_cpu = len(cpus) > 1 and shutil.which("taskset")
    if one_cpu:  # what a machine busy with other work leaves fuse
        for k in ("fuse", "floor"):
            cmds[f"{k}, 1 CPU"] = ["taskset", "-c", str(cpus[-1]), *cmds[k]]
    # cold first: each command's first run, with nothing compiled yet
    cold = {k: wall(c, _cold_env(tmp / f"cold-pycache-{n}"))[0]
            for n, (k, c) in enumerate(cmds.items()) if k != "own"}
    cpu: dict = {}
    med = medians(cmds, repeats, cpu=cpu)
    frames = sum(1 for _ in open(tmp / "dumps.fused.jsonl", "rb")) - 1
    where = "every CPU" if not one_cpu else f"{len(cpus)} CPUs"
    rows = [
        {"name": f"{label}, json.dumps layout: kinfuse fuse (wall, {where}, warm)",
         "value": round(med["fuse"], 2), "unit": "s",
         "note": f"{label}: 2 sensors x 6 people, {frames} fused frames; kinfuse fuse "
                 f"{frames / med['fuse']:.0f} frames/s wall on json.dumps files, "
                 f"{frames / med['own']:.0f} on kinfuse's own layout; the tight floor "
                 f"(benchmarks/orjson_loop.py: a fresh interpreter parses every input line with "
                 f"orjson and writes one orjson line per frame of the first sensor, buffered) "
                 f"{med['floor']:.2f} s; warm: medians of {repeats} interleaved runs after a "
                 f"warm-up round; cold: each command's first run with an empty bytecode prefix "
                 f"(every module compiled from source; the OS file cache stays warm)"},
        {"name": f"{label}, json.dumps layout: the orjson floor (wall, {where}, warm)",
         "value": round(med["floor"], 2), "unit": "s"},
    ]

    def ratio_row(name, a, b, target=None):
        r = a / b
        row = {"name": f"{label}: {name}", "value": round(r, 2), "unit": "x",
               "note": f"{label}, {name}: fuse {a:.2f} s, floor {b:.2f} s wall"}
        if target is not None:
            row.update(target=f"<= {target:g}", ok=r <= target)
        return row

    rows.append(ratio_row(f"fuse / orjson floor ({where}, warm)", med["fuse"], med["floor"],
                          2.0))
    rows.append(ratio_row(f"fuse / orjson floor ({where}, cold)", cold["fuse"], cold["floor"]))
    if one_cpu:
        rows.append(ratio_row("fuse / orjson floor (1 CPU, warm)", med["fuse, 1 CPU"],
                              med["floor, 1 CPU"]))
        rows.append(ratio_row("fuse / orjson floor (1 CPU, cold)", cold["fuse, 1 CPU"],
                              cold["floor, 1 CPU"]))
    rows.append(ratio_row("fuse / orjson floor, CPU time (user + system, warm)", cpu["fuse"],
                          cpu["floor"]))
    rows[-1]["note"] = rows[-1]["note"].replace(" wall", " CPU")
    vs_own = med["fuse"] / med["own"]
    rows.append({"name": f"{label}: fuse of json.dumps files / of kinfuse's own layout",
                 "value": round(vs_own, 2), "unit": "x", "target": "<= 1.2", "ok": vs_own <= 1.2})
    return rows


def _hwm_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return 0


def peak_memory_mb(cmd: list[str]) -> tuple[float, float]:
    """(peak RSS of the command's largest process, sum of its processes' peaks) in MB, from
    /proc VmHWM polled every 20 ms while it runs (not ru_maxrss: that survives fork and exec,
    so a child of this process would report this benchmark's own size)."""
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, cwd=tempfile.gettempdir())
    peaks: dict[int, int] = {}
    while proc.poll() is None:
        pids = [proc.pid]
        try:
            with open(f"/proc/{proc.pid}/task/{proc.pid}/children") as f:
                pids += [int(p) for p in f.read().split()]
        except OSError:
            pass
        for pid in pids:
            peaks[pid] = max(peaks.get(pid, 0), _hwm_kb(pid))
        time.sleep(0.02)
    if proc.returncode:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}")
    return max(peaks.values()) / 1024.0, sum(peaks.values()) / 1024.0


def memory_rows(session: Path, tmp: Path) -> list[dict]:
    extrinsics = session / "truth" / "extrinsics.json"
    one = cut(session, tmp / "one_minute", 0, 60 * 30)
    peaks = {}
    for label, paths in (("1 min", one), ("5 min", sorted(session.glob("*.bodies.jsonl")))):
        peaks[label] = peak_memory_mb(kinfuse("--quiet", "fuse", *paths, "-e", extrinsics,
                                              "-o", tmp / "mem.fused.jsonl"))
    ratio = peaks["5 min"][1] / peaks["1 min"][1]
    return [{"name": f"fuse peak RSS, {k} (2 sensors x 6 people), all processes",
             "value": round(v[1], 1), "unit": "MB",
             "note": f"{k}: largest process {v[0]:.1f} MB"} for k, v in peaks.items()] + [
        {"name": "fuse peak RSS, 5 min / 1 min", "value": round(ratio, 3), "unit": "x",
         "target": "<= 1.2", "ok": ratio <= 1.2,
         "note": "peak RSS: the sum of VmHWM of the fuse process and any process it starts "
                 "(polled in /proc every 20 ms)"}]


def run(quick: bool = True) -> list[dict]:
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="kinfuse-bench-startup-") as tmp:
        tmp = Path(tmp)
        _PYCACHE["dir"] = tmp / "pycache"
        short = record(tmp / "short", 12, 6)
        small = cut(short, tmp / "small", 300, 3)
        extrinsics = short / "truth" / "extrinsics.json"
        rows += startup_rows(small, extrinsics, tmp,
                             quick_size("bench_startup", "repeats", 5) if quick else 9)
        rows += import_rows(quick_size("bench_startup", "import_repeats", 3) if quick else 7)
        rows += fresh_install_rows(small, extrinsics, tmp,
                                   quick_size("bench_startup", "warm_repeats", 2) if quick else 2)
        rows += layout_rows(short, tmp / "l12",
                            quick_size("bench_startup", "layout_repeats", 3) if quick else 3,
                            "crowd 12 s")
        if not quick:
            long = record(tmp / "long", 300, 6)
            (tmp / "l300").mkdir()
            rows += layout_rows(long, tmp / "l300", 3, "crowd 5 min")
            rows += memory_rows(long, tmp)
        _PYCACHE["dir"] = None
    return rows
