#!/usr/bin/env python3
"""Markdown tables of a run.sh results directory (bench JSON, GPU JSON, guard, o2a).
usage: python3 benches/gpu/summarize.py RESULTS_DIR  > table.md"""
import json, os, sys

d = sys.argv[1]
def load(name):
    p = os.path.join(d, name)
    return json.load(open(p)) if os.path.exists(p) else None

REF = {  # floor, official eager, official compile, target native, target stateful
    "cosmos": (42.8, "281–291", "88.2", 56, 25),
    "fastwam": (45.5, "844", "345", 59, 22),
    "motus": (51.0, "1295–1406", "1854", 72, 55),
}
TITLE = {"cosmos": "Cosmos Policy", "fastwam": "Fast-WAM-IDM", "motus": "Motus"}
f = lambda v, n=1: "-" if v is None else f"{v:.{n}f}"
pct = lambda v: "-" if v is None else f"{100*v:.1f}%"
gib = lambda b: "-" if b is None else f"{b/2**30:.2f}"

signed = lambda v: "-" if v is None else f"{100*v:+.1f}%"

def branch_ms(g):
    """`steps a, b; prepare x, y` (GPU ms per replan by branch) from a GPU JSON mode, if it has them."""
    st, pr = (g or {}).get("branch_step_ms_per_replan"), (g or {}).get("branch_prepare_ms_per_replan")
    if st is None or pr is None:
        return "-"
    return f"steps {', '.join(f(v) for v in st)}; prepare {', '.join(f(v) for v in pr)}"

def cost_weighted(g):
    """`+8.1% (ms/layers ×native: 0.37/0.34, 0.29/0.27)` from a GPU JSON mode, if it has the check."""
    g = g or {}
    if g.get("gpu_vs_cost_weighted_layers") is None:
        return "-"
    pairs = zip(g.get("branch_step_ms_vs_native") or [], g.get("branch_step_layers_vs_native") or [])
    by = ", ".join(f"{f(a,2)}/{f(b,2)}" for a, b in pairs)
    return signed(g["gpu_vs_cost_weighted_layers"]) + (f" (steps ms/layers ×native: {by})" if by else "")

def bench_table(kind, title):
    print(f"\n### {title}\n")
    print("| model | mode | GPU ms/replan mean | p50 | p95 | O2A ms mean | p50 | p95 | ×native (GPU) | layer evals/replan | ×native (layers) | GPU/layers − 1 | GPU ms/replan by branch | GPU/cost-weighted layers − 1 | r_RR | skip | r_OR | coverage | action RMSE vs native |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for m in REF:
        # the Cosmos-only concurrent section was once named `concurrent`
        j = load(f"{kind}_{m}.json") or (load("concurrent.json") if kind == "concurrent" and m == "cosmos" else None)
        if not j and kind in ("concurrent", "eager", "nolt"):
            continue
        if not j:
            print(f"| {TITLE[m]} | (not run) |" + " |" * 17); continue
        gj = load(f"{kind}_{m}-gpu.json") or (load("concurrent-gpu.json") if kind == "concurrent" and m == "cosmos" else None)
        gm = (gj or {}).get("modes") or {}
        nat = j["modes"].get("native")
        for k, r in j["modes"].items():
            g = r["gpu_ms_per_replan"]; le = r["layer_evals_per_replan"]
            xg = g / nat["gpu_ms_per_replan"] if nat else None
            xl = le / nat["layer_evals_per_replan"] if nat and nat["layer_evals_per_replan"] else None
            dev = (xg / xl - 1) if xg and xl else None
            print(f"| {TITLE[m]} | {k} | {f(g)} | {f(r['gpu_ms_p50'])} | {f(r['gpu_ms_p95'])} | {f(r['o2a_ms'])} | {f(r['o2a_ms_p50'])} | {f(r['o2a_ms_p95'])} | {f(xg,3)} | {f(le,1)} | {f(xl,3)} | {signed(dev)} | {branch_ms(gm.get(k))} | {cost_weighted(gm.get(k))} | {pct(r['r_rr'])} | {pct(r['skip_fraction'])} | {pct(r['r_or'])} | {pct(r['coverage'])} | {'-' if r['action_rmse_vs_native'] is None else format(r['action_rmse_vs_native'], '.3e')} |")

def targets():
    print("\n### Against the targets (GPU ms per replan, H100 bf16 batch 1; forced paper rates for stateful)\n")
    print("| model | FLOP floor | official eager | official torch.compile | target native | **wamachine native** | native / floor | target stateful | **wamachine stateful** | vs official eager | no_tr | no_or | no_rr |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for m, (floor, eager, comp, tn, ts) in REF.items():
        j = load(f"bench_{m}.json") or load(f"stateful_{m}.json")
        mo = j["modes"] if j else {}
        g = lambda k: mo.get(k, {}).get("gpu_ms_per_replan")
        e = float(eager.split("–")[0])
        print(f"| {TITLE[m]} | {floor} | {eager} | {comp} | ≤ {tn} | {f(g('native'))} | {f(g('native')/floor if g('native') else None,2)}× | ≤ {ts} | {f(g('stateful'))} | {f(e/g('stateful') if g('stateful') else None,1)}× | {f(g('no_tr'))} | {f(g('no_or'))} | {f(g('no_rr'))} |")

def gpu_table():
    print("\n### Peak GPU memory and CUDA driver calls per replan (interposer counts)\n")
    print("| model | run | mode | param cache | peak pool used GiB | inside DiT spans: HtoD / DtoH / other memcpy / syncs / launches | whole replan cycle: HtoD / DtoH (bytes) / syncs | engine gate+result reads |")
    print("|---|---|---|---|---|---|---|---|")
    for kind in ("bench", "stateful", "natural", "nocache", "eager", "nolt", "concurrent"):
        for m in REF:
            name = f"{kind}_{m}"
            j = load(f"{name}-gpu.json") or (load("concurrent-gpu.json") if name == "concurrent_cosmos" else None)
            if not j: continue
            for k, g in j["modes"].items():
                if not g: continue
                s = g.get("per_replan_inside_dit_spans"); t = g.get("per_replan_total")
                sp = "not counted" if not s else f"{s['htod']:.1f} / {s['dtoh']:.1f} / {s['other_memcpy']:.1f} / {s['syncs']:.1f} / {s['launches']:.0f}"
                tt = "not counted" if not t else f"{t['htod']:.1f} / {t['dtoh']:.1f} ({t['dtoh_bytes']:.0f} B) / {t['syncs']:.1f}" + (" (incl. reference replan)" if g.get("total_includes_untimed_native_reference") else "")
                print(f"| {TITLE[m]} | {kind} | {k} | {g['param_cache']} | {gib(g['peak_pool_used_bytes'])} | {sp} | {tt} | {f(g.get('engine_host_reads_per_replan'),1)} |")

def guard():
    j = load("guard.json")
    if not j: return
    print("\n### Accuracy guard: bf16 GPU vs f32 CPU, golden small configs\n")
    print("| model | output | ‖Δ‖/‖ref‖ | max\\|Δ\\|/max\\|ref\\| |")
    print("|---|---|---|---|")
    for m, v in j.get("guard", {}).items():
        if "error" in v:
            print(f"| {m} | ERROR {v['error'][:80]} | | |"); continue
        for key in sorted(k[:-4] for k in v if k.endswith(".rel") and not k.endswith(".max_rel")):
            print(f"| {m} | {key} | {v[key+'.rel']:.2e} | {format(v[key+'.max_rel'], '.2e') if key+'.max_rel' in v else '-'} |")

def o2a():
    j = load("o2a.json")
    if not j: return
    print("\n### O2A breakdown (full size, random bf16 weights; GPU ms by CUDA events, median; wall ms with sync)\n")
    print("| model | part | shape | GPU ms | wall ms |")
    print("|---|---|---|---|---|")
    for m, v in j.get("o2a", {}).items():
        if "error" in v:
            print(f"| {m} | ERROR {v['error'][:100]} | | | |"); continue
        print(f"| {TITLE[m]} | VAE {v['vae']} encode | {v['vae_encode_shape']} | {v['vae_encode']['gpu_ms']:.2f} | {v['vae_encode']['wall_ms']:.2f} |")
        print(f"| {TITLE[m]} | VAE {v['vae']} decode | {v['vae_decode_shape']} | {v['vae_decode']['gpu_ms']:.2f} | {v['vae_decode']['wall_ms']:.2f} |")
        q = v.get("qwen3vl")
        if q:
            print(f"| {TITLE[m]} | Qwen3-VL-2B forward | {q['tokens']} tokens ({q['image_tokens']} image) | {q['forward']['gpu_ms']:.2f} | {q['forward']['wall_ms']:.2f} |")
        b = load(f"bench_{m}.json") or load(f"stateful_{m}.json")
        if b:
            n = b["modes"]["native"]
            print(f"| {TITLE[m]} | DiT native replan (bench) | — | {n['gpu_ms_per_replan']:.1f} | O2A {f(n['o2a_ms'])} |")

bench_table("bench", "Ablation, acceptance forced to the paper's rates (`--set or.force=rate:… --set rr.force=rate:…`)")
targets()
bench_table("stateful", "Native + stateful, acceptance forced to the paper's rates (short form of the ablation)")
bench_table("natural", "Stateful with natural gates (seeded random weights' own acceptance)")
bench_table("nocache", "Native with candle's small-upload cache off (finding 1 A/B)")
bench_table("eager", "Native with the block segments run eagerly (`--no-cuda-graphs`; CUDA-graph A/B)")
bench_table("nolt", "Native with the cuBLASLt linears off (`WAMACHINE_FUSED` without `lt_gemm`; the `lt_gemm` A/B)")
bench_table("concurrent", "Forced rates, prefix on the episode worker thread during 100 ms of simulated execution per chunk (O2A excludes a prefix that finished in time)")
gpu_table(); guard(); o2a()
