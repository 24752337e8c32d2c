"""Benchmark: how fast a lighter's tools open hairgi's output.

    .venv/bin/python benches/open_output.py [OUTPUT]   (default: out/groom_gi.usdc from `make demo`)

Times, in a fresh process: importing pxr, opening the output stage (which
sublayers the scene) and reading every point of one frame. Prints one line.
"""

import os
import subprocess
import sys

CODE = """
import sys, time
t0 = time.perf_counter()
from pxr import Usd, UsdGeom
import numpy as np
t1 = time.perf_counter()
stage = Usd.Stage.Open(sys.argv[1])
t2 = time.perf_counter()
frame = Usd.TimeCode(stage.GetStartTimeCode())
n = 0
for prim in Usd.PrimRange(stage.GetPrimAtPath("/HairGI")):
    if prim.IsA(UsdGeom.Points):
        n += len(np.asarray(UsdGeom.Points(prim).GetPointsAttr().Get(frame)))
t3 = time.perf_counter()
print(f"import pxr {t1 - t0:.3f} s, open stage {t2 - t1:.3f} s, read {n} points of one frame {t3 - t2:.3f} s")
"""


def main():
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(root, "out", "groom_gi.usdc")
    if not os.path.exists(out):
        sys.exit(f"{out}: not found (run `make demo` first, or name an output)")
    proc = subprocess.run([sys.executable, "-c", CODE, out], capture_output=True, text=True, check=True)
    print(f"{out}: {proc.stdout.strip()}")


if __name__ == "__main__":
    main()
