#!/usr/bin/env python3
"""Compares two safetensors files of f32 tensors with the same keys (no numpy: the standard
library only): prints the largest absolute difference and the relative L2 distance
||a - b|| / ||a|| over all tensors, and exits 1 when that distance exceeds TOL (default 1e-4).

    python3 same_weights.py A.safetensors B.safetensors [TOL]
"""
import array, json, math, struct, sys


def read(path):
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        data = f.read()
    header.pop("__metadata__", None)
    out = {}
    for name, t in header.items():
        if t["dtype"] != "F32":
            sys.exit(f"{path}: {name} is {t['dtype']}, this script reads F32 only")
        a, b = t["data_offsets"]
        out[name] = array.array("f", data[a:b])
    return out


def main():
    a, b = read(sys.argv[1]), read(sys.argv[2])
    tol = float(sys.argv[3]) if len(sys.argv) > 3 else 1e-4
    if a.keys() != b.keys():
        sys.exit(f"different keys: {sorted(a.keys() ^ b.keys())[:5]}")
    worst, diff2, norm2, identical = 0.0, 0.0, 0.0, True
    for k in a:
        for x, y in zip(a[k], b[k]):
            d = abs(x - y)
            identical &= x == y
            worst = max(worst, d)
            diff2 += d * d
            norm2 += x * x
    rel = math.sqrt(diff2 / max(norm2, 1e-30))
    print(f"{len(a)} tensors: {'bit-identical' if identical else 'differ'}; max |a - b| {worst:.3e}, ||a - b|| / ||a|| {rel:.3e} (tol {tol:g})")
    sys.exit(0 if rel <= tol else 1)


main()
