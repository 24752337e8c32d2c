"""The progress display of ``hairgi bake``: on a terminal (a pty here), a status
line per stage and one line per finished stage; silent with ``--no-progress``
and when stderr is not a terminal."""

from __future__ import annotations

import os
import re
import select
import subprocess
import sys
import time

import pytest

pty = pytest.importorskip("pty")


def _bake_on_pty(args, timeout=300):
    """Runs ``python -m hairgi bake ARGS`` with stderr on a pseudo-terminal;
    returns (exit code, everything written to the terminal)."""
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "hairgi", "bake", *map(str, args)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    out = b""
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # the child closed the terminal
                    break
                if not chunk:
                    break
                out += chunk
            elif proc.poll() is not None:
                break
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    return proc.returncode, out.decode("utf-8", "replace")


def _finished(text):
    """The lines that stay: {(frame, stage): (n_in, n_out or None, seconds)}."""
    found = {}
    for line in re.split(r"[\r\n]+", text):
        m = re.match(r"hairgi  (.+?)  (\S+(?: field)?) +(?:([\d,]+) -> ([\d,]+)  )?in ([\d.]+) s", line)
        if m:
            n_in = int(m.group(3).replace(",", "")) if m.group(3) else None
            n_out = int(m.group(4).replace(",", "")) if m.group(4) else None
            found[(m.group(1), m.group(2))] = (n_in, n_out, float(m.group(5)))
    return found


def test_progress_on_a_terminal(groom, tmp_path):
    out, report = tmp_path / "o.usdc", tmp_path / "r.json"
    code, text = _bake_on_pty([groom, "--out", out, "--report", report, "--frames", "1:2"])
    assert code == 0, text
    done = _finished(text)
    # Every stage of each frame leaves a line with its time; the counts are the report's.
    import json

    rep = json.loads(report.read_text())
    for i, f in enumerate(rep["frame_reports"]):
        frame = f"frame {f['time']:g} ({i + 1}/2)"
        for s in f["stages"]:
            if s["stage"] in ("normals", "triangulate"):
                continue  # short: no line of their own
            key = (frame, s["stage"])
            assert key in done, f"no finished line for {key}:\n{text}"
            n_in, n_out, seconds = done[key]
            assert (n_in, n_out) == (s["n_in"], s["n_out"]), (key, done[key], s)
            assert seconds == pytest.approx(s["seconds"], abs=0.01)
    assert ("plan at 1", "read") in done and ("plan at 1", "plan") in done
    assert ("after the bake", "save") in done
    # The GI counts its receivers as it goes: done/total, rate, ETA, elapsed.
    assert re.search(r"frame 1 \(1/2\)  gi +[\d,]+/[\d,]+ +\d+%  [\d,]+/s  ETA [\d.]+ s  elapsed [\d.]+ s", text), text
    # Nothing is left on the status line at the end.
    assert text.rstrip(" \r").endswith("\n"), repr(text[-200:])


def test_progress_off(groom, tmp_path):
    code, text = _bake_on_pty([groom, "--out", tmp_path / "o.usdc", "--frames", "1", "--no-gi", "--no-progress"])
    assert code == 0 and text == "", repr(text)
    # Not a terminal: silent by default.
    proc = subprocess.run([sys.executable, "-m", "hairgi", "bake", str(groom), "--out", str(tmp_path / "p.usdc"),
                           "--frames", "1", "--no-gi"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
