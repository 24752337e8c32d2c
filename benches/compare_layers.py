"""Compare every attribute value of two USD layers bit for bit.

    .venv/bin/python benches/compare_layers.py BEFORE.usdc AFTER.usdc

Every attribute spec's default value and time samples, compared as bytes
(so NaN equals NaN and -0 differs from +0). Prints how many values were
compared and which differ; exit 0 when none differ, 1 otherwise. The check a
refactor or a speed-up of a stage must pass (docs/filter.md, "Checking that a
change leaves the output unchanged").
"""
import sys

import numpy as np
from pxr import Sdf


def values(path):
    """(attribute path, 'default' or time) -> value, over the whole layer."""
    layer = Sdf.Layer.FindOrOpen(path)
    if layer is None:
        raise SystemExit(f"{path}: cannot open the layer")
    out = {}

    def visit(p):
        spec = layer.GetObjectAtPath(p)
        if isinstance(spec, Sdf.AttributeSpec):
            if spec.HasDefaultValue():
                out[(str(p), "default")] = spec.default
            for t in layer.ListTimeSamplesForPath(p):
                out[(str(p), t)] = layer.QueryTimeSample(p, t)

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return out


def as_bytes(v):
    a = np.asarray(v)
    if a.dtype != object:
        return a.dtype.str, a.shape, a.tobytes()
    return repr(v)


def main():
    if len(sys.argv) != 3:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    a, b = values(sys.argv[1]), values(sys.argv[2])
    only = sorted(set(a) ^ set(b), key=str)
    for k in only[:20]:
        print("  in one layer only:", k)
    differ = [k for k in a.keys() & b.keys() if as_bytes(a[k]) != as_bytes(b[k])]
    print(f"{len(a.keys() & b.keys())} values compared, {len(differ)} differ, {len(only)} in one layer only")
    for k in sorted(differ, key=str)[:20]:
        print("  differs:", k)
    return 1 if differ or only else 0


if __name__ == "__main__":
    sys.exit(main())
