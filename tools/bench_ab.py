"""The 100 Hz loop's CPU share, one checkout against another, in alternating runs.

Each side runs its own loop rig (tools.bench_loop_runs._rig: the Service in-process, flying
laps against the same checkout's vfo-sim with odometry at the loop's rate) from its own
directory, and reports the CPU of its whole process (every thread, /proc schedstat) per second
of a timed run. The pairs alternate in ABBA order, so a machine that slows down during the
run weighs on both sides alike.

Why: on a shared VM the same code's CPU share moves by about 2x from hour to hour (a9463f3
measured 3.7 % when issue 17 was filed and 6.3-8.0 % on 2026-12-23), so a change to the tick
is judged by the ratio of the two sides, measured in the same minutes.

    python -m tools.bench_ab BEFORE [AFTER] [--pairs 6] [--seconds 20] [--rate-hz 100]
                             [--target RATIO] [--pure] [--json]

BEFORE, AFTER: a directory holding a checkout, or a commit of this repository (exported with
`git archive` into a temporary directory, its compiled modules built by `pip wheel` as an
install builds them). AFTER defaults to this checkout. When one side has no compiled
controller, both run pure Python (or with --pure), so the comparison stays like for like.
--target: the highest after / before ratio that passes (issue 17: 3.0 / 3.7 = 0.81).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from tools.bench import loadavg
from tools.bench_common import ROOT, BenchConfig, Result, Row, Target
from tools.bench_loop_runs import host_steal_s
from vfo_rt.core.native import PURE_ENV

RIG = Path("tools") / "bench_loop_runs.py"  # what a side must have (since a9463f3)
RUNNER = Path(__file__).resolve().parent / "bench_ab_run.py"


class SideError(Exception):
    """A side that cannot be measured (with the reason)."""


@dataclass
class Side:
    name: str  # "before" / "after"
    spec: str  # as given: a directory or a commit
    root: Path
    compiled: bool = False
    runs: list[dict] = field(default_factory=list)


def order(pair: int) -> tuple[str, str]:
    """ABBA: even pairs run before then after, odd pairs after then before."""
    return ("before", "after") if pair % 2 == 0 else ("after", "before")


def summarize(before: list[float], after: list[float]) -> dict[str, float | list[float]]:
    """CPU shares of the two sides (pair i = before[i], after[i]): the medians, their ratio
    (after / before) and each pair's ratio with their median."""
    if not before or len(before) != len(after):
        raise ValueError("one share per side per pair, at least one pair")
    if min(before) <= 0:
        raise ValueError("a before share <= 0: nothing was measured")
    pairs = [a / b for a, b in zip(after, before)]
    mb, ma = statistics.median(before), statistics.median(after)
    return {"before_share": mb, "after_share": ma, "ratio": ma / mb, "pair_ratios": pairs,
            "pair_ratio_median": statistics.median(pairs)}


def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, check=False)


def export_commit(commit: str, dest: Path) -> None:
    """This repository's `commit` as files in dest (no .git); SideError if it is not one."""
    if shutil.which("git") is None:
        raise SideError(f"{commit!r} is not a directory and git is not installed")
    ok = _git("rev-parse", "--verify", "--quiet", f"{commit}^{{commit}}")
    if ok.returncode != 0:
        raise SideError(f"{commit!r} is neither a directory nor a commit of {ROOT}")
    tar = _git("archive", "--format=tar", commit)
    if tar.returncode != 0:
        raise SideError(f"git archive {commit}: {tar.stderr.decode(errors='replace').strip()}")
    dest.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(tar.stdout)) as t:
        if hasattr(tarfile, "data_filter"):  # Python >= 3.11.4
            t.extractall(dest, filter="data")
        else:
            t.extractall(dest)  # our own repository's files


def build_native(root: Path, work: Path) -> None:
    """Build root's wheel (pip, isolated, as an install does) and copy its compiled modules and
    the generated sources they were built from into root. A failed build leaves root pure."""
    out = work / f"wheel-{root.name}"
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps",
                          "-w", str(out), str(root)], capture_output=True, text=True,
                          check=False)
    wheels = list(out.glob("*.whl")) if res.returncode == 0 else []
    if not wheels:
        print(f"bench_ab: building {root} failed; it runs pure Python\n{res.stderr[-2000:]}",
              file=sys.stderr)
        return
    with zipfile.ZipFile(wheels[0]) as z:
        for name in z.namelist():
            top = Path(name).parts[0]
            generated = name.endswith(".so") or (
                Path(name).name.startswith("_") and name.endswith("_native.py"))
            if generated and top in ("vfo_rt", "firmware_sim") and not (root / name).exists():
                (root / name).write_bytes(z.read(name))


def _controller(root: Path) -> str:
    """The controller root's code would run: 'mypyc' or 'python'."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    env.pop(PURE_ENV, None)
    res = subprocess.run([sys.executable, "-c", "from vfo_rt.core import vfo; "
                          "print(vfo.IMPLEMENTATION)"], cwd=root, env=env,
                         capture_output=True, text=True, check=False)
    return res.stdout.strip() or "?"


def prepare(name: str, spec: str, work: Path, build: bool) -> Side:
    path = Path(spec)
    if path.is_dir():
        root = path.resolve()
    else:
        root = work / name
        export_commit(spec, root)
        if build:
            build_native(root, work)
    if not (root / RIG).is_file():
        raise SideError(f"{spec}: no {RIG} (the loop rig this compares; commits since a9463f3 "
                        "of 2026-12-15 have it)")
    return Side(name, spec, root, compiled=_controller(root) == "mypyc")


def run_side(side: Side, rate_hz: float, seconds: float, pure: bool) -> dict:
    env = {**os.environ, "PYTHONPATH": str(side.root)}
    if pure:
        env[PURE_ENV] = "1"
    else:
        env.pop(PURE_ENV, None)
    res = subprocess.run([sys.executable, str(RUNNER), f"{rate_hz:g}", f"{seconds:g}"],
                         cwd=side.root, env=env, capture_output=True, text=True,
                         timeout=seconds + 120, check=False)
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("{")]
    if res.returncode != 0 or not lines:
        raise SideError(f"{side.name} ({side.spec}) run failed, exit {res.returncode}:\n"
                        + res.stderr[-3000:])
    run = json.loads(lines[-1])
    side.runs.append(run)
    return run


def compare(before: str, after: str, pairs: int, seconds: float, rate_hz: float = 100.0,
            pure: bool = False, progress: bool = False) -> dict:
    """Measure both sides in alternating pairs; the summary with each side's runs, the load
    average and the hypervisor's steal meanwhile. SideError when a side cannot be measured."""
    with tempfile.TemporaryDirectory(prefix="vfo-bench-ab-") as tmp:
        sides = {n: prepare(n, spec, Path(tmp), build=not pure)
                 for n, spec in (("before", before), ("after", after))}
        pure = pure or not all(sd.compiled for sd in sides.values())
        load0, steal0 = loadavg(), host_steal_s()
        for i in range(pairs):
            for name in order(i):
                try:
                    run = run_side(sides[name], rate_hz, seconds, pure)
                except subprocess.TimeoutExpired as exc:
                    raise SideError(f"{name} ({sides[name].spec}) ran past {exc.timeout} s") \
                        from exc
                if progress:
                    print(f"pair {i + 1} {name:6s} {run['cpu_share'] * 100:6.2f} %  "
                          f"{run['cpu_per_tick_s'] * 1e6:5.0f} us a tick  "
                          f"{run['ticks']} ticks", flush=True)
        load1, steal1 = loadavg(), host_steal_s()
    s = summarize([r["cpu_share"] for r in sides["before"].runs],
                  [r["cpu_share"] for r in sides["after"].runs])
    return {"rate_hz": rate_hz, "seconds": seconds, "pairs": pairs,
            "controller": "python" if pure else "mypyc", "load_average": [load0, load1],
            "steal_s": steal1 - steal0,
            **{n: {"spec": sd.spec, "code": sd.root.as_posix(), "runs": sd.runs}
               for n, sd in sides.items()}, **s}


def describe(d: dict) -> str:
    """The comparison in words (the CLI's text and the benchmark's note)."""
    pr = ", ".join(f"{x:.3f}" for x in d["pair_ratios"])
    return (f"{d['rate_hz']:g} Hz CPU share, median of {d['pairs']} alternating pairs of "
            f"{d['seconds']:g} s runs ({d['controller']} controller on both): before "
            f"({d['before']['spec']}) {d['before_share'] * 100:.2f} %, after "
            f"({d['after']['spec']}) {d['after_share'] * 100:.2f} %; after / before "
            f"{d['ratio']:.3f}, pair ratios {pr} (median {d['pair_ratio_median']:.3f}); 1-min "
            f"load average {d['load_average'][0]} -> {d['load_average'][1]}, hypervisor steal "
            f"meanwhile {d['steal_s'] * 1e3:.0f} ms (all CPUs)")


# Issue 17's CPU target, "<= 3 % (now 3.7 %)", as the ratio it meant, against the code it was
# measured on: the same code measured 6.3-8.0 % on 2026-12-23 (BENCHMARKS.md, round 9).
ISSUE17_BEFORE = "a9463f3"
ISSUE17_RATIO = 3.0 / 3.7


def bench_ab(cfg: BenchConfig) -> Result:
    """tools.bench's `ab`: this checkout's 100 Hz CPU share against ISSUE17_BEFORE's."""
    pairs, seconds = (1, 1.0) if cfg.tiny else (2, 5.0) if cfg.quick else (6, 15.0)
    res = Result()
    try:
        d = compare(ISSUE17_BEFORE, str(ROOT), pairs, seconds, pure=cfg.tiny)
    except SideError as exc:
        res.notes.append(f"ab: not measured: {exc}")
        return res
    target = Target(f"<= {ISSUE17_RATIO:.2f}x", lambda v, b: b is not None
                    and v <= ISSUE17_RATIO * b)
    res.rows.append(Row(f"loop 100 Hz CPU share against {ISSUE17_BEFORE} (issue 17's code), "
                        "alternating runs", d["after_share"], "%", d["before_share"],
                        ISSUE17_BEFORE, target, scale=100.0))
    res.notes.append("ab: " + describe(d))
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_ab", description=__doc__.split(
        "\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("before", help="directory holding a checkout, or a commit")
    ap.add_argument("after", nargs="?", default=str(ROOT),
                    help="directory or commit (default: this checkout)")
    ap.add_argument("--pairs", type=int, default=6, help="alternating pairs of runs (6)")
    ap.add_argument("--seconds", type=float, default=20.0, help="timed seconds a run (20)")
    ap.add_argument("--rate-hz", type=float, default=100.0, help="loop rate (100)")
    ap.add_argument("--target", type=float, help="highest after / before ratio that passes")
    ap.add_argument("--pure", action="store_true", help="both sides as pure Python")
    ap.add_argument("--json", action="store_true", help="one JSON object instead of text")
    a = ap.parse_args(argv)
    if a.pairs < 1 or not a.seconds > 0 or not 1 <= a.rate_hz <= 1000:
        ap.error("--pairs >= 1, --seconds > 0 and --rate-hz in 1..1000")
    try:
        d = compare(a.before, a.after, a.pairs, a.seconds, a.rate_hz, a.pure,
                    progress=not a.json)
    except SideError as exc:
        print(f"bench_ab: {exc}", file=sys.stderr)
        return 2
    d["target"] = a.target
    d["verdict"] = None if a.target is None else ("PASS" if d["ratio"] <= a.target else "MISS")
    if a.json:
        print(json.dumps(d))
    else:
        print(describe(d))
        if a.target is not None:
            print(f"target after / before <= {a.target:g}: {d['verdict']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
