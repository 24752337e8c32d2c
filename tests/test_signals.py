"""Interrupted runs: SIGINT and SIGTERM sent to a real ``hairgi bake`` subprocess.

Each signal is sent twice: while a frame is being computed (in the core), and
while the finished layer sits in its temporary file beside the output (during
``--verify``, which runs before the layer is renamed into place). Either way
the run exits 128 + the signal number, prints no traceback, leaves nothing at
the output or report path and no temporary file behind.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT, run_cli

FAST = ["--microbuffer", "4", "--light-samples", "2", "--max-solid-angle", "0.5", "--mesh-spacing", "3"]


@pytest.fixture(scope="module")
def long_groom(tmp_path_factory):
    """A groom whose bake takes several seconds a frame on this machine."""
    out = tmp_path_factory.mktemp("long") / "groom.usda"
    subprocess.run([sys.executable, str(ROOT / "examples" / "make_groom.py"), str(out), "--curves", "1200", "--frames", "3"],
                   check=True, capture_output=True)
    return out


def _cpu_seconds(pid):
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wait_for(proc, ready, what, timeout=300):
    t0 = time.monotonic()
    while not ready():
        assert proc.poll() is None, f"the bake ended (exit {proc.returncode}) before {what}: make the scene longer\n{proc.stderr.read()}"
        assert time.monotonic() - t0 < timeout, f"no {what} after {timeout} s"
        time.sleep(0.02)


def _start(args):
    return subprocess.Popen([sys.executable, "-m", "hairgi", "bake", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _temps(folder):
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_during_a_frame(long_groom, tmp_path, signum):
    out, report = tmp_path / "gi.usdc", tmp_path / "gi.json"
    proc = _start([long_groom, "--out", out, "--report", report, "--no-progress"])
    # Past starting Python and usd-core (about 1 CPU s): reading the scene or in the core.
    _wait_for(proc, lambda: _cpu_seconds(proc.pid) > 2.5, "2.5 CPU seconds")
    proc.send_signal(signum)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, stderr
    assert f"interrupted ({signal.Signals(signum).name}); nothing written" in stderr
    assert "Traceback" not in stderr and "panicked" not in stderr, stderr
    assert not out.exists() and not report.exists()
    assert _temps(tmp_path) == []


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_while_the_layer_is_in_its_temporary_file(long_groom, tmp_path, signum):
    out, report = tmp_path / "gi.usdc", tmp_path / "gi.json"
    proc = _start([long_groom, "--out", out, "--report", report, "--no-progress", "--frames", "1", "--curve-fraction", "0.05",
                   *FAST, "--verify", "50", "--verify-rays", "64", "--verify-truth", "tubes"])
    # The verify runs between writing the temporary layer and renaming it; the
    # tube truth (building every curve's tube) keeps that window wide enough
    # to be signalled in: the native truth closes it in a fraction of a second.
    _wait_for(proc, lambda: any(n.startswith("gi.tmp-") and n.endswith(".usdc") for n in _temps(tmp_path)),
              "temporary layer beside the output")
    # Sent again every 0.25 s until the run ends, as a user presses Ctrl-C
    # again: about one first signal in six sent during the tube truth used to
    # be lost. One place where Python swallows it is a callback (an import
    # lock's clean-up: "Exception ignored in ... _get_module_lock"), which the
    # run's unraisable hook now answers by sending the signal again
    # (test_an_interrupt_python_could_not_raise_is_sent_again).
    t0 = time.monotonic()
    while proc.poll() is None and time.monotonic() - t0 < 120:
        proc.send_signal(signum)
        try:
            proc.wait(0.25)
        except subprocess.TimeoutExpired:
            pass
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, stderr
    assert "Traceback" not in stderr, stderr
    assert not out.exists() and not report.exists()
    assert _temps(tmp_path) == [], "the temporary layer was left behind"


def test_stale_temporary_files_do_not_disturb_the_next_run(long_groom, tmp_path):
    """Files a killed run (SIGKILL: no clean-up) left beside the output, under the
    names this and older versions use, are neither reused nor taken for the output."""
    out = tmp_path / "gi.usda"
    proc = _start([out.parent / "missing.usda", "--out", out])  # any process id to name stale files after
    proc.wait()
    stale = [tmp_path / f"gi.tmp-{proc.pid}.usda", tmp_path / f"gi.tmp-{os.getpid()}-abc123.usda",
             tmp_path / f"gi.usda.report.json.tmp-{os.getpid()}"]
    for p in stale:
        p.write_text("#usda 1.0\n(half a layer")
    before = long_groom.read_bytes()
    killed = _start([long_groom, "--out", out, "--no-progress"])
    _wait_for(killed, lambda: _cpu_seconds(killed.pid) > 2.5, "2.5 CPU seconds")
    killed.kill()
    killed.wait()
    assert not out.exists()
    assert long_groom.read_bytes() == before, "the killed run changed its input"
    run_cli("bake", long_groom, "--out", out, "--report", tmp_path / "gi.usda.report.json", "--no-progress", "--frames", "1",
            "--curve-fraction", "0.05", "--no-gi", check=0)
    from pxr import Usd

    stage = Usd.Stage.Open(str(out))
    assert stage.GetPrimAtPath("/HairGI/World/Character/Hair").IsValid()
    assert json.loads((tmp_path / "gi.usda.report.json").read_text())["frames"] == [1.0]
    for p in stale:
        assert p.read_text() == "#usda 1.0\n(half a layer", f"{p.name} was written through"
    assert sorted(_temps(tmp_path)) == sorted(p.name for p in stale)


def test_an_interrupt_python_could_not_raise_is_sent_again(monkeypatch):
    """Where the signal handler runs inside a callback (an import lock's clean-up),
    Python reports its exception as unraisable and carries on: the run's hook
    sends the signal again instead of printing it; anything else is printed as
    before."""
    import types

    from hairgi import cli
    from hairgi.errors import Interrupted

    sent, printed = [], []
    monkeypatch.setattr(cli.os, "kill", lambda pid, signum: sent.append((pid, signum)))
    hook = cli._interrupt_again_when_swallowed(printed.append)
    hook(types.SimpleNamespace(exc_value=Interrupted(signal.SIGTERM)))
    assert sent == [(os.getpid(), signal.SIGTERM)] and printed == []
    other = types.SimpleNamespace(exc_value=ValueError("x"))
    hook(other)
    assert printed == [other] and len(sent) == 1


def test_an_interrupt_a_cpp_call_wrapped_is_still_an_interrupt(monkeypatch, capsys):
    """Where the signal lands as usd-core's Boost.Python returns, the interrupt
    comes back as the cause of a SystemError ("returned a result with an
    exception set"): the run still exits 128 + the signal number and says it
    was interrupted; any other error propagates as before."""
    from hairgi import cli
    from hairgi.errors import Interrupted

    def wrapped(argv):
        try:
            raise Interrupted(signal.SIGINT)
        except Interrupted as exc:
            raise SystemError("<Boost.Python.function object> returned a result with an exception set") from exc

    monkeypatch.setattr(cli, "_main", wrapped)
    assert cli.main(["bake"]) == 128 + signal.SIGINT
    assert "interrupted (SIGINT)" in capsys.readouterr().err

    def failing(argv):
        raise SystemError("not an interrupt")

    monkeypatch.setattr(cli, "_main", failing)
    with pytest.raises(SystemError, match="not an interrupt"):
        cli.main(["bake"])

