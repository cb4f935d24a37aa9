#!/usr/bin/env python3
"""Summarize a kernel trace written by libkernelprof.so (benches/gpu/kernelprof.c).

    python3 benches/gpu/kprof.py TRACE.csv[.gz] [--gap-ms 2] [--top 25] [--segments] [--spans]
                                 [--span-kernels FIRST COUNT]

The trace is cut into segments at GPU idle gaps longer than --gap-ms (a replan's DiT work is one
or a few segments; host-side stepping between replans leaves the GPU idle). Printed: kernel
classes and the top kernels by GPU time, busy time (union of kernel intervals) against the
segments' wall span, and with --segments one line per segment. With --spans (a trace taken with
WAMACHINE_SPAN_MARKERS=1): the DiT spans between the dit_span_begin / dit_span_end marker kernels,
their GPU time, the kernel time inside them and the idle rest, per group of spans separated by
more than --group-gap-ms without a span (e.g. the native and the stateful mode of one bench).
With --span-kernels FIRST COUNT: spans FIRST..FIRST+COUNT one per line, with their busy time and
their kernels by GPU time (calls × µs per call), to tell a video step from a prefill or an
action step and see what each costs.
"""
import argparse
import collections
import gzip
import re

CLASSES = [  # (class, pattern on the kernel name), first match wins
    ("gemm", r"gemm|xmma|cutlass|nvjet|cublas|splitK|reduce_1Block"),
    ("attention", r"flash_attn|softmax"),
    ("norm", r"layer_norm|rms_norm|qk_norm"),
    ("modulate/gate", r"modulate|gated_add"),
    ("bias/act", r"bias_act"),
    ("rope", r"rope"),
    ("copy kernels", r"copy|ucopy|cast|where|index|cat|fill"),
    ("candle elementwise", r"badd|bmul|bsub|bdiv|affine|uneg|usqr|usqrt|uexp|silu|gelu|reduce|sum|max|min"),
]


def classify(name):
    for cls, pat in CLASSES:
        if re.search(pat, name):
            return cls
    return "other"


def load(path):
    opener = gzip.open if path.endswith(".gz") else open
    rows = []
    with opener(path, "rt") as f:
        for line in f:
            parts = line.rstrip("\n").split(",", 7)
            if len(parts) < 8 or parts[0] not in ("kernel", "copy", "memset"):
                if parts and parts[0] == "dropped":
                    print(f"warning: {parts[1]} records dropped")
                continue
            kind, start, end, graph, stream, a, b, name = parts
            if kind == "copy":
                name = {"1": "memcpy HtoD", "2": "memcpy DtoH", "8": "memcpy DtoD"}.get(b, f"memcpy kind {b}")
            elif kind == "memset":
                name = "memset"
            rows.append((int(start), int(end), int(graph), int(stream), kind, name))
    rows.sort()
    return rows


def segments(rows, gap_ns):
    seg, last_end = [], None
    for r in rows:
        if last_end is not None and r[0] - last_end > gap_ns:
            yield seg
            seg = []
        seg.append(r)
        last_end = r[1] if last_end is None else max(last_end, r[1])
    if seg:
        yield seg


def busy(seg):
    total, cur_s, cur_e = 0, None, None
    for s, e, *_ in seg:
        if cur_e is None or s > cur_e:
            if cur_e is not None:
                total += cur_e - cur_s
            cur_s, cur_e = s, e
        else:
            cur_e = max(cur_e, e)
    return total + (cur_e - cur_s if cur_e is not None else 0)


def dit_spans(rows):
    """(start, end) of every DiT span: from a begin marker's end to the next end marker's start."""
    spans, start = [], None
    for s, e, g, st, kind, name in rows:
        if name == "dit_span_begin":
            start = e
        elif name == "dit_span_end" and start is not None:
            spans.append((start, s))
            start = None
    return spans


def span_report(rows, group_gap_ns):
    work = [r for r in rows if r[5] not in ("dit_span_begin", "dit_span_end")]
    spans = dit_spans(rows)
    if not spans:
        print("\nno span markers in the trace (take it with WAMACHINE_SPAN_MARKERS=1)")
        return
    groups, cur = [], [spans[0]]
    for sp in spans[1:]:
        if sp[0] - cur[-1][1] > group_gap_ns:
            groups.append(cur)
            cur = []
        cur.append(sp)
    groups.append(cur)
    print(f"\nDiT spans (marker kernels), groups split at > {group_gap_ns / 1e6:.0f} ms without a span")
    print(f"{'group':>5} {'spans':>6} {'span ms':>10} {'kernel ms':>10} {'idle ms':>9} {'idle %':>7} {'mean span us':>13}")
    i = 0
    for gi, grp in enumerate(groups):
        total = sum(e - s for s, e in grp)
        inside = 0
        for s, e in grp:
            while i < len(work) and work[i][1] <= s:
                i += 1
            clipped, j = [], i
            while j < len(work) and work[j][0] < e:
                a, b = work[j][0], work[j][1]
                if b > s:
                    clipped.append((max(a, s), min(b, e)))
                j += 1
            inside += busy(clipped) if clipped else 0
        print(f"{gi:>5} {len(grp):>6} {total / 1e6:>10.2f} {inside / 1e6:>10.2f} {(total - inside) / 1e6:>9.2f} "
              f"{100 * (total - inside) / max(total, 1):>7.1f} {total / len(grp) / 1e3:>13.1f}")


def span_kernels(rows, first, count, top=6):
    work = [r for r in rows if r[5] not in ("dit_span_begin", "dit_span_end")]
    spans = dit_spans(rows)
    print(f"\n{'span':>5} {'span ms':>8} {'busy ms':>8} {'kernels':>8}  top kernels (calls x µs)")
    i = 0
    for k, (s, e) in enumerate(spans[first:first + count], start=first):
        while i < len(work) and work[i][0] < s:
            i += 1
        inside, j = [], i
        while j < len(work) and work[j][0] < e:
            inside.append(work[j])
            j += 1
        calls, ns = collections.Counter(), collections.Counter()
        for a, b, *_, name in inside:
            calls[name] += 1
            ns[name] += b - a
        tops = ", ".join(f"{n[:36]} {calls[n]}x{ns[n] / calls[n] / 1e3:.1f}" for n, _ in ns.most_common(top))
        print(f"{k:>5} {(e - s) / 1e6:>8.3f} {busy(inside) / 1e6 if inside else 0:>8.3f} {len(inside):>8}  {tops}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("trace")
    ap.add_argument("--gap-ms", type=float, default=2.0)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--segments", action="store_true")
    ap.add_argument("--skip", type=int, default=0, help="drop the first N segments (warm-up)")
    ap.add_argument("--spans", action="store_true", help="DiT spans between the marker kernels")
    ap.add_argument("--group-gap-ms", type=float, default=200.0)
    ap.add_argument("--span-kernels", type=int, nargs=2, metavar=("FIRST", "COUNT"))
    args = ap.parse_args()
    rows = load(args.trace)
    if args.spans:
        span_report(rows, args.group_gap_ms * 1e6)
    if args.span_kernels:
        span_kernels(rows, *args.span_kernels)
    segs = list(segments(rows, args.gap_ms * 1e6))[args.skip:]
    rows = [r for s in segs for r in s]
    if not rows:
        print("no records")
        return
    span = sum(max(r[1] for r in s) - s[0][0] for s in segs)
    bsy = sum(busy(s) for s in segs)
    ktime = sum(r[1] - r[0] for r in rows)
    in_graph = sum(r[1] - r[0] for r in rows if r[2])
    print(f"{len(segs)} segments (gap > {args.gap_ms} ms), {len(rows)} records; span {span / 1e6:.2f} ms, "
          f"busy {bsy / 1e6:.2f} ms ({100 * bsy / span:.1f} %), idle inside segments {(span - bsy) / 1e6:.2f} ms; "
          f"kernel time in graphs {100 * in_graph / max(ktime, 1):.1f} %")
    by_cls = collections.defaultdict(lambda: [0, 0])
    by_name = collections.defaultdict(lambda: [0, 0])
    for s, e, g, st, kind, name in rows:
        c = classify(name) if kind == "kernel" else name
        by_cls[c][0] += 1
        by_cls[c][1] += e - s
        by_name[name][0] += 1
        by_name[name][1] += e - s
    print(f"\n{'class':<20} {'calls':>8} {'ms':>10} {'%':>6} {'µs/call':>9}")
    for c, (n, t) in sorted(by_cls.items(), key=lambda kv: -kv[1][1]):
        print(f"{c:<20} {n:>8} {t / 1e6:>10.2f} {100 * t / ktime:>6.1f} {t / n / 1e3:>9.2f}")
    print(f"\n{'kernel':<90} {'calls':>8} {'ms':>10} {'µs/call':>9}")
    for name, (n, t) in sorted(by_name.items(), key=lambda kv: -kv[1][1])[: args.top]:
        print(f"{name[:90]:<90} {n:>8} {t / 1e6:>10.2f} {t / n / 1e3:>9.2f}")
    if args.segments:
        print(f"\n{'seg':>4} {'start ms':>10} {'span ms':>9} {'busy ms':>9} {'kernels':>8} {'graphs':>7}")
        t0 = segs[0][0][0]
        for i, s in enumerate(segs):
            sp = max(r[1] for r in s) - s[0][0]
            print(f"{i:>4} {(s[0][0] - t0) / 1e6:>10.2f} {sp / 1e6:>9.3f} {busy(s) / 1e6:>9.3f} {len(s):>8} "
                  f"{len({r[2] for r in s if r[2]}):>7}")


if __name__ == "__main__":
    main()
