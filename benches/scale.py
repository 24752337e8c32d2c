#!/usr/bin/env python
"""Scale benchmark: seconds per stage, points in and out and peak memory of
``hairgi bake`` on production-size grooms, and how each grows with the number
of curves and of CVs per curve (docs/scale.md).

    .venv/bin/python benches/scale.py                      # the no-GI rows (about 3 min on 2 cores)
    .venv/bin/python benches/scale.py --gi 7500x100,15000x100,30000x100
    .venv/bin/python benches/scale.py --only 30000x400 --gi 30000x400
    make scale-bench                                       # the first line

Grooms come from ``examples/make_groom.py`` (style head, one frame): a base of
7,500 curves x 100 CVs, 2x and 4x the curves (at 100 CVs), 2x and 4x the CVs
(at 7,500 curves), both 4x (30,000 x 400, 12M CVs), and 5,000 curves x 2,400
CVs (12M CVs in long curves). They are made once into ``--work`` and reused.

Each bake runs as its own process with stderr on a pseudo-terminal, so its
progress display is on: the bench reads the stage lines as they come and
samples the child's resident memory (``/proc/PID/status`` VmRSS) every 20 ms,
which gives the memory peak per stage (and between stages: "after X" is the
work between the end of X and the start of the next, e.g. the bridge turning
results into numpy arrays). The whole run's peak is the kernel's (``wait4``
ru_maxrss). Seconds, counts and stage names come from the run's ``--report``.
``--trace SIZE`` runs one bake in this process under ``tracemalloc`` (numpy's
arrays are traced, usd-core's and the core's allocations are not) for the
Python share of the peak.

Results go to ``--json`` (all rows) and ``--md`` (docs/scale.md); the growth
exponent of a quantity along an axis is the log-log slope from 1x to 4x:
log(v(4x) / v(1x)) / log 4 (1: linear; quantities under 0.05 s are too noisy
to fit and are left out). The load average is printed beside each row: the
machine may be shared, and timings mean little without it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import select
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GROOM = ROOT / "examples" / "make_groom.py"

BASE = (7500, 100)
# (curves, CVs per curve): the base, 2x and 4x curves, 2x and 4x CVs, both 4x, long curves.
SIZES = [(7500, 100), (15000, 100), (30000, 100), (7500, 200), (7500, 400), (30000, 400), (5000, 2400)]
CURVE_AXIS = [(7500, 100), (15000, 100), (30000, 100)]
CV_AXIS = [(7500, 100), (7500, 200), (7500, 400)]
# Stages too short to have a line of their own on the display; in the tables all the same.
STAGE_ORDER = ["plan", "read", "bake", "filter", "normals", "triangulate", "fade", "surfels", "direct",
               "near field", "gi", "transfer", "write", "save"]
MIN_FIT_SECONDS = 0.05

LINE = re.compile(r"hairgi  (?P<frame>.+?)  (?P<stage>near field|[a-z]+) +(?P<rest>.*)$")


def size_name(size):
    return f"{size[0]}x{size[1]}"


def parse_size(text):
    try:
        c, v = text.lower().split("x")
        return int(c), int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected CURVESxCVS, e.g. 7500x100") from None


def make_groom(size, work, python):
    path = work / f"head_{size_name(size)}.usdc"
    if path.exists():
        return path, None
    t0 = time.perf_counter()
    subprocess.run([python, str(GROOM), str(path), "--curves", str(size[0]), "--cvs", str(size[1]), "--frames", "1"],
                   check=True, capture_output=True)
    return path, time.perf_counter() - t0


def rss_kb(pid):
    """(VmRSS, RssAnon) of a process in kB: all resident memory, and the part not
    backed by a file (RssFile, the rest, holds the mapped libraries and the input
    .usdc, which usd-core maps and reads arrays from without a copy)."""
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(("VmRSS:", "RssAnon:")):
                    out[line.split(":")[0]] = int(line.split()[1])
    except OSError:
        pass
    return (out["VmRSS"], out.get("RssAnon", 0)) if "VmRSS" in out else None


def bake(groom, out_dir, gi, python, threads):
    """One ``hairgi bake`` on a pty; returns the row (report stages, memory per stage, peak)."""
    import pty

    tag = groom.stem + ("_gi" if gi else "_nogi")
    out, report = out_dir / f"{tag}.usdc", out_dir / f"{tag}.report.json"
    args = [python, "-m", "hairgi", "bake", str(groom), "--out", str(out), "--report", str(report)]
    if not gi:
        args.append("--no-gi")
    if threads:
        args += ["--threads", str(threads)]
    load = os.getloadavg()
    master, slave = pty.openpty()
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    current = ("", "start")
    stage_rss: dict[str, tuple] = {}
    order: list[str] = []
    text = b""
    pending = ""

    def note(key, kb):
        frame, stage = key
        name = stage if frame.startswith("frame") or not frame else f"{stage} ({frame})"
        if name not in stage_rss:
            order.append(name)
            stage_rss[name] = (0, 0)
        if kb is not None:
            stage_rss[name] = (max(stage_rss[name][0], kb[0]), max(stage_rss[name][1], kb[1]))

    while True:
        ready, _, _ = select.select([master], [], [], 0.02)
        if ready:
            try:
                chunk = os.read(master, 65536)
            except OSError:
                chunk = b""
            if not chunk:
                break
            text += chunk
            pending += chunk.decode("utf-8", "replace")
            parts = re.split(r"[\r\n]", pending)
            pending = parts.pop()
            for part in parts:
                m = LINE.match(part.strip())
                if not m:
                    continue
                key = (m["frame"], m["stage"])
                if re.search(r"\bin [\d.]+ s", m["rest"]) and "elapsed" not in m["rest"]:
                    current = (key[0], f"after {key[1]}")  # finished
                else:
                    current = key
        kb = rss_kb(proc.pid)
        note(current, kb)
        if not ready and proc.poll() is not None:
            break
    _, code, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    os.close(master)
    proc.returncode = os.waitstatus_to_exitcode(code)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(args)}: exit {proc.returncode}\n{text.decode('utf-8', 'replace')[-2000:]}")
    rep = json.loads(report.read_text())
    stages = {}
    for s in rep["plan"].get("stages", []):
        stages["plan"] = {"seconds": s["seconds"], "n_in": s["n_in"], "n_out": s["n_out"]}
    stages["plan read"] = {"seconds": rep["plan"]["read_seconds"], "n_in": None, "n_out": None}
    for s in rep["frame_reports"][0]["stages"]:
        stages[s["stage"]] = {"seconds": s["seconds"], "n_in": s["n_in"], "n_out": s["n_out"],
                              "shared": isinstance(s.get("stats"), dict) and bool(s["stats"].get("shared_with_plan"))}
    for p in (out, report):
        p.unlink(missing_ok=True)
    return {
        "groom": groom.name, "gi": gi, "wall_seconds": wall, "run_seconds": rep["seconds"],
        "peak_rss_mb": usage.ru_maxrss / 1024.0, "user_seconds": usage.ru_utime, "system_seconds": usage.ru_stime,
        "load_before": load, "load_after": os.getloadavg(), "stages": stages,
        "rss_mb_by_stage": [(name, stage_rss[name][0] / 1024.0, stage_rss[name][1] / 1024.0) for name in order],
        "threads": threads or os.cpu_count(),
    }


def trace(groom, out_dir):
    """One bake in this process under tracemalloc: the Python-traced share of memory."""
    import tracemalloc

    sys.path.insert(0, str(ROOT / "usd_bridge" / "python"))
    import hairgi
    from hairgi import usd_io

    marks = []
    read_frame = usd_io.read_frame

    def traced_read(*args, **kwargs):
        frame = read_frame(*args, **kwargs)
        marks.append(("after a read", tracemalloc.get_traced_memory()[0]))
        return frame

    usd_io.read_frame = traced_read
    tracemalloc.start()
    stage = usd_io.open_stage(str(groom))
    out = out_dir / (groom.stem + "_trace.usdc")
    hairgi.bake(stage, str(out), params={"stages": {"gi": False}}, progress=False)
    current, peak = tracemalloc.get_traced_memory()
    snap = tracemalloc.take_snapshot()
    tracemalloc.stop()
    usd_io.read_frame = read_frame
    out.unlink(missing_ok=True)
    top = [(str(s.traceback[0]), s.size / 2**20) for s in snap.statistics("lineno")[:5]]
    return {"groom": groom.name, "traced_peak_mb": peak / 2**20, "traced_end_mb": current / 2**20,
            "marks_mb": [(m, v / 2**20) for m, v in marks], "top_at_end_mb": top}


def slope(a, b, factor=4.0):
    if a is None or b is None or a <= 0 or b <= 0:
        return None
    return math.log(b / a) / math.log(factor)


def fmt(x, digits=2):
    return "—" if x is None else f"{x:.{digits}f}"


def write_md(rows, traces, path, gens):
    by = {(r["groom"], r["gi"]): r for r in rows}

    def row_of(size, gi):
        return by.get((f"head_{size_name(size)}.usdc", gi))

    lines = []
    w = lines.append
    w("<!-- Written by benches/scale.py; rerun it rather than editing the tables. -->")
    w("")
    w("## The numbers")
    w("")
    w(f"Machine: {os.cpu_count()} cores, {platform.machine()}, Python {platform.python_version()}; "
      "each row one `hairgi bake` of one frame, run alone by the bench (other work on the machine shows in the "
      "load average, 1-minute, before the run). Seconds are wall-clock from the run's report; peak RSS is the "
      "process's (ru_maxrss).")
    w("")
    for gi in (False, True):
        sizes = [s for s in SIZES if row_of(s, gi)]
        if not sizes:
            continue
        w(f"### {'GI on (the defaults)' if gi else '`--no-gi` (every stage but the GI and the transfer)'}")
        w("")
        stage_names = []
        for s in sizes:
            for name in row_of(s, gi)["stages"]:
                if name not in stage_names:
                    stage_names.append(name)
        stage_names.sort(key=lambda n: (["plan read"] + STAGE_ORDER).index(n) if n in ["plan read"] + STAGE_ORDER else 99)
        w("| curves × CVs | CVs | " + " | ".join(stage_names) + " | run | peak RSS | load |")
        w("|---|---|" + "---|" * len(stage_names) + "---|---|---|")
        for s in sizes:
            r = row_of(s, gi)
            cells = []
            for n in stage_names:
                st = r["stages"].get(n)
                cells.append("" if st is None else f"{st['seconds']:.2f}" + (" (shared)" if st.get("shared") else ""))
            w(f"| {s[0]:,} × {s[1]:,} | {s[0] * s[1] / 1e6:.2f}M | " + " | ".join(cells)
              + f" | {r['run_seconds']:.1f} | {r['peak_rss_mb']:,.0f} MB | {r['load_before'][0]:.1f} |")
        w("")
        w("Points in → out per stage:")
        w("")
        w("| curves × CVs | bake (CVs → points) | filter | fade | gi (receivers) | transfer (CVs) | write |")
        w("|---|---|---|---|---|---|---|")
        for s in sizes:
            r = row_of(s, gi)

            def io(n):
                st = r["stages"].get(n)
                return "" if st is None or st["n_in"] is None else f"{st['n_in']:,} → {st['n_out']:,}"
            w(f"| {s[0]:,} × {s[1]:,} | " + " | ".join(io(n) for n in ("bake", "filter", "fade", "gi", "transfer", "write")) + " |")
        w("")
        # Growth exponents.
        for pts, label in ((CURVE_AXIS, "the curves (at 100 CVs)"), (CV_AXIS, "the CVs per curve (at 7,500 curves)")):
            # 1x to 4x; to 2x when the 4x row is missing (GI rows not run yet).
            far = next((p for p in pts[::-1] if p != pts[0] and row_of(p, gi)), None)
            a, b = row_of(pts[0], gi), (row_of(far, gi) if far else None)
            if a is None or b is None:
                continue
            factor = (far[0] * far[1]) / (pts[0][0] * pts[0][1])
            w(f"Growth with {label}, 1× → {factor:g}× ({size_name(pts[0])} → {size_name(far)}), as the exponent k of "
              "v ∝ size^k:")
            w("")
            cells, heads = [], []
            for n in stage_names:
                sa, sb = a["stages"].get(n), b["stages"].get(n)
                if sa is None or sb is None:
                    continue
                heads.append(n)
                fit = sa["seconds"] >= MIN_FIT_SECONDS and sb["seconds"] >= MIN_FIT_SECONDS and not sa.get("shared")
                cells.append(fmt(slope(sa["seconds"], sb["seconds"], factor)) if fit else "—")
            heads += ["run", "peak RSS", "baked points", "kept points"]
            cells += [fmt(slope(a["run_seconds"], b["run_seconds"], factor)), fmt(slope(a["peak_rss_mb"], b["peak_rss_mb"], factor)),
                      fmt(slope(a["stages"]["bake"]["n_out"], b["stages"]["bake"]["n_out"], factor)),
                      fmt(slope(a["stages"]["filter"]["n_out"], b["stages"]["filter"]["n_out"], factor)) if "filter" in a["stages"] else "—"]
            w("| " + " | ".join(heads) + " |")
            w("|" + "---|" * len(heads))
            w("| " + " | ".join(cells) + " |")
            w("")
        # Memory by stage for the largest rows.
        for s in [(30000, 400), (5000, 2400)]:
            r = row_of(s, gi)
            if r is None:
                continue
            w(f"Resident memory by stage, {s[0]:,} × {s[1]:,}{' with GI' if gi else ', --no-gi'}, MB (largest 20 ms sample "
              "while the stage ran; \"after X\": between the end of X and the next stage; anonymous: not backed by a "
              "file, i.e. without the libraries and the mapped input .usdc):")
            w("")
            w("| | " + " | ".join(x[0] for x in r["rss_mb_by_stage"]) + " |")
            w("|---|" + "---|" * len(r["rss_mb_by_stage"]))
            w("| resident | " + " | ".join(f"{x[1]:,.0f}" for x in r["rss_mb_by_stage"]) + " |")
            if all(len(x) > 2 for x in r["rss_mb_by_stage"]):
                w("| anonymous | " + " | ".join(f"{x[2]:,.0f}" for x in r["rss_mb_by_stage"]) + " |")
            w("")
    for t in traces:
        w(f"Python-traced memory (tracemalloc: numpy arrays and Python objects; not usd-core's Vt arrays nor the "
          f"core's), one in-process bake of {t['groom']}, `--no-gi`: peak {t['traced_peak_mb']:,.0f} MB; after each "
          "read: " + ", ".join(f"{v:,.0f} MB" for _, v in t["marks_mb"]) + ".")
        w("")
    if gens:
        w("Generating the grooms (`examples/make_groom.py --frames 1`, wall-clock, when this bench made them): "
          + ", ".join(f"{k} {gens[k]:.1f} s" for k in map(size_name, SIZES) if k in gens) + ".")
        w("")
    text = "\n".join(lines) + "\n"
    doc = Path(path)
    if doc.exists():
        old = doc.read_text()
        a, b = "<!-- scale.py: begin -->", "<!-- scale.py: end -->"
        if a in old and b in old:
            text = old.split(a)[0] + a + "\n" + text + b + old.split(b)[1]
    doc.write_text(text)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/hairgi-scale"), help="grooms and outputs (kept: grooms are reused)")
    ap.add_argument("--only", type=parse_size, action="append", help="only this size (repeatable), e.g. 30000x400")
    ap.add_argument("--gi", default="", help="sizes to also bake with the GI, comma-separated (all: every size)")
    ap.add_argument("--no-nogi", action="store_true", help="skip the --no-gi rows (with --gi)")
    ap.add_argument("--trace", type=parse_size, help="also one in-process bake of this size under tracemalloc")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="rows as JSON (default: WORK/scale.json); rows of "
                    "earlier runs there are kept unless rerun")
    ap.add_argument("--tables-only", action="store_true", help="bake nothing: write --md from the rows in --json")
    ap.add_argument("--md", type=Path, default=None, help="write the tables into this file between the "
                    "scale.py markers (docs/scale.md)")
    a = ap.parse_args(argv)
    python = sys.executable
    a.work.mkdir(parents=True, exist_ok=True)
    json_path = a.json or (a.work / "scale.json")
    data = json.loads(json_path.read_text()) if json_path.exists() else {"rows": [], "traces": [], "generate": {}}
    sizes = [] if a.tables_only else (a.only or SIZES)
    gi_sizes = [] if a.tables_only else SIZES if a.gi == "all" else [parse_size(x) for x in a.gi.split(",") if x.strip()]
    for size in sorted(set(sizes) | set(gi_sizes), key=lambda s: SIZES.index(s) if s in SIZES else len(SIZES)):
        groom, gen = make_groom(size, a.work, python)
        if gen is not None:
            data["generate"][size_name(size)] = gen
            print(f"made {groom.name} in {gen:.1f} s", flush=True)
        for gi in ([] if a.no_nogi or size not in sizes else [False]) + ([True] if size in gi_sizes else []):
            row = bake(groom, a.work, gi, python, a.threads)
            data["rows"] = [r for r in data["rows"] if not (r["groom"] == row["groom"] and r["gi"] == row["gi"])] + [row]
            st = ", ".join(f"{k} {v['seconds']:.2f}" for k, v in row["stages"].items())
            print(f"{groom.name} {'GI' if gi else 'no GI'}: {row['run_seconds']:.1f} s, peak {row['peak_rss_mb']:,.0f} MB, "
                  f"load {row['load_before'][0]:.1f}; {st}", flush=True)
            json_path.write_text(json.dumps(data, indent=1))
    if a.trace and not a.tables_only:
        groom, _ = make_groom(a.trace, a.work, python)
        t = trace(groom, a.work)
        data["traces"] = [x for x in data["traces"] if x["groom"] != t["groom"]] + [t]
        print(f"traced {groom.name}: peak {t['traced_peak_mb']:,.0f} MB", flush=True)
        json_path.write_text(json.dumps(data, indent=1))
    if a.md:
        write_md(data["rows"], data["traces"], a.md, data["generate"])
        print(f"wrote {a.md}")


if __name__ == "__main__":
    main()
