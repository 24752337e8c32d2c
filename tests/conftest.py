"""Shared fixtures of the scene tests: generated scenes and a way to run the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HAIRGI_SHARED", ROOT.parent / "shared"))
CONFORMANCE = SHARED / "usd_conformance"


def run_cli(*args, check=None, env=None):
    """Runs ``python -m hairgi ARGS``; returns the CompletedProcess."""
    proc = subprocess.run([sys.executable, "-m", "hairgi", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=600)
    if check is not None:
        assert proc.returncode == check, f"exit {proc.returncode}, expected {check}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    return proc


def bake_cli(src, out_dir, *extra, name="out.usda", check=0):
    """Bakes ``src`` into ``out_dir/name``; returns (output path, report dict)."""
    out = Path(out_dir) / name
    report = Path(out_dir) / (name + ".report.json")
    proc = run_cli("bake", src, "--out", out, "--report", report, "--no-progress", *extra, check=check)
    rep = json.loads(report.read_text()) if report.exists() and check == 0 else None
    return out, rep, proc


@pytest.fixture(scope="session")
def fixtures_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("fixtures")
    subprocess.run([sys.executable, str(ROOT / "tests" / "fixtures" / "make_fixtures.py"), str(out)], check=True,
                   capture_output=True)
    return out


@pytest.fixture(scope="session")
def groom(tmp_path_factory):
    """A small animated groom from the example generator (fast enough for tests)."""
    out = tmp_path_factory.mktemp("groom") / "groom.usda"
    subprocess.run([sys.executable, str(ROOT / "examples" / "make_groom.py"), str(out), "--curves", "600",
                    "--frames", "3"], check=True, capture_output=True)
    return out
