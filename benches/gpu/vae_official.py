#!/usr/bin/env python3
"""PyTorch baseline: time the official Wan2.1 / Wan2.2 VAE code (random weights).

    python benches/gpu/vae_official.py [--json OUT.json] [--only NAME[,NAME..]]
                                       [--warmup 3] [--reps 10] [--fp32-all]
                                       [--device cpu --tiny]   # CPU smoke test

The official sources are loaded by path from --official (default .gpu/official:
wan21_vae.py = Wan2.1 wan/modules/vae.py, wan22_vae.py = Wan2.2 wan/modules/vae2_2.py).
Pure-python wheels in --pylib (default .gpu/pylib, e.g. einops) go on sys.path as a
fallback for machines without them installed.

The models are built through the official wrappers (WanVAE, Wan2_2_VAE) so that the
config and the latent mean/std `scale` are exactly theirs; only the checkpoint load is
replaced by a seeded random init. Timed: the chunked model-level `encode(x, scale)` /
`decode(z, scale)` (each clears the feature cache itself), under no_grad and, for bf16
rows, autocast(bfloat16). CUDA events around each call; median and min over --reps.
"""
import argparse
import contextlib
import hashlib
import importlib.util
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# (name, family, op, full shape, tiny shape, dtype)
ROWS = [
    ("wan21_enc_13x224", "wan21", "encode", (1, 3, 13, 224, 224), (1, 3, 13, 32, 32), "bf16"),
    ("wan21_enc_1x224", "wan21", "encode", (1, 3, 1, 224, 224), (1, 3, 1, 32, 32), "bf16"),
    ("wan21_dec_9x28", "wan21", "decode", (1, 16, 9, 28, 28), (1, 16, 9, 4, 4), "bf16"),
    ("wan21_dec_2x28", "wan21", "decode", (1, 16, 2, 28, 28), (1, 16, 2, 4, 4), "bf16"),
    ("wan22_enc_1x224x448", "wan22", "encode", (1, 3, 1, 224, 448), (1, 3, 1, 32, 64), "bf16"),
    ("wan22_enc_1x384x320", "wan22", "encode", (1, 3, 1, 384, 320), (1, 3, 1, 64, 32), "bf16"),
    ("wan22_dec_3x14x28", "wan22", "decode", (1, 48, 3, 14, 28), (1, 48, 3, 2, 4), "bf16"),
    ("wan22_dec_3x24x20", "wan22", "decode", (1, 48, 3, 24, 20), (1, 48, 3, 4, 2), "bf16"),
    ("wan21_enc_13x224_fp32", "wan21", "encode", (1, 3, 13, 224, 224), (1, 3, 13, 32, 32), "fp32"),
]

# Channel widths for --tiny (everything else stays as the official config).
TINY = {"wan21": {"dim": 8}, "wan22": {"dim": 8, "dec_dim": 16}}

FILES = {"wan21": "wan21_vae.py", "wan22": "wan22_vae.py"}


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--official", type=Path, default=REPO / ".gpu/official")
    p.add_argument("--pylib", type=Path, default=REPO / ".gpu/pylib")
    p.add_argument("--device", default="cuda")
    p.add_argument("--tiny", action="store_true", help="small widths and 32px frames")
    p.add_argument("--only", action="append", default=[],
                   help="run rows whose name contains NAME (repeatable, comma-separated)")
    p.add_argument("--fp32-all", action="store_true", help="add an fp32 row for every bf16 row")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path)
    return p.parse_args()


def load_official(path, name):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Cfg(Exception):
    """Carries the kwargs the official factory passes to WanVAE_."""


def official_cfg(mod, video_vae, **factory_kwargs):
    """Run the official `_video_vae` factory up to model construction; return its cfg."""
    real = mod.WanVAE_

    def capture(**cfg):
        raise _Cfg(cfg)

    mod.WanVAE_ = capture
    try:
        video_vae(**factory_kwargs)
    except _Cfg as c:
        return c.args[0]
    finally:
        mod.WanVAE_ = real
    raise RuntimeError("official _video_vae did not construct WanVAE_")


def build(torch, family, mod, device, seed, overrides):
    """Build via the official wrapper, with random init in place of the checkpoint load."""
    captured = {}
    real = mod._video_vae

    def factory(**kwargs):
        cfg = official_cfg(mod, real, **{**kwargs, **overrides})
        captured.update(cfg)
        torch.manual_seed(seed)
        return mod.WanVAE_(**cfg)

    mod._video_vae = factory
    try:
        wrapper = (mod.WanVAE if family == "wan21" else mod.Wan2_2_VAE)(
            vae_pth=None, device=device)
    finally:
        mod._video_vae = real
    return wrapper, captured


def make_input(torch, op, shape, seed, device):
    g = torch.Generator().manual_seed(seed)
    if op == "encode":
        x = torch.rand(shape, generator=g) * 2 - 1
    else:
        x = torch.randn(shape, generator=g)
    return x.to(device)


def time_call(torch, fn, warmup, reps, cuda):
    with torch.no_grad():
        out = None
        for _ in range(warmup):
            out = fn()
        if cuda:
            torch.cuda.synchronize()
            base = torch.cuda.memory_allocated()
            torch.cuda.reset_peak_memory_stats()
        times = []
        for _ in range(reps):
            del out
            if cuda:
                start = torch.cuda.Event(enable_timing=True)
                end = torch.cuda.Event(enable_timing=True)
                start.record()
                out = fn()
                end.record()
                end.synchronize()
                times.append(start.elapsed_time(end))
            else:
                t0 = time.perf_counter()
                out = fn()
                times.append((time.perf_counter() - t0) * 1e3)
        peak = torch.cuda.max_memory_allocated() if cuda else None
        finite = bool(torch.isfinite(out).all())
    mem = {}
    if cuda:
        mem = {"peak_mib": round(peak / 2**20, 1), "peak_over_base_mib": round((peak - base) / 2**20, 1)}
    return times, tuple(out.shape), finite, mem


def main():
    args = parse_args()
    if args.pylib.is_dir():
        sys.path.extend(str(w) for w in sorted(args.pylib.glob("*.whl")))
    import torch

    rows = list(ROWS)
    if args.fp32_all:
        rows += [(n + "_fp32", f, o, s, t, "fp32") for n, f, o, s, t, d in ROWS
                 if d == "bf16" and (n + "_fp32") not in {r[0] for r in ROWS}]
    only = [s for o in args.only for s in o.split(",") if s]
    if only:
        rows = [r for r in rows if any(s in r[0] for s in only)]
    if not rows:
        sys.exit(f"no row matches --only {only}")

    device = torch.device(args.device)
    cuda = device.type == "cuda"
    card = torch.cuda.get_device_name(device) if cuda else "cpu"
    print(f"# card={card} torch={torch.__version__} cuda={torch.version.cuda} "
          f"tiny={args.tiny} warmup={args.warmup} reps={args.reps}", flush=True)

    report = {"card": card, "torch": torch.__version__, "cuda": torch.version.cuda,
              "device": str(device), "tiny": args.tiny, "seed": args.seed,
              "warmup": args.warmup, "cudnn_benchmark": torch.backends.cudnn.benchmark,
              "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32,
              "official": {}, "configs": {}, "rows": []}
    header = f"{'name':24} {'shape':22} {'dtype':5} {'median_ms':>10} {'min_ms':>10} {'peak_MiB':>9}  out_shape"
    lines = []

    for family in ("wan21", "wan22"):
        fam_rows = [r for r in rows if r[1] == family]
        if not fam_rows:
            continue
        path = args.official / FILES[family]
        report["official"][family] = {"file": str(path),
                                      "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
        mod = load_official(path, f"official_{family}_vae")
        overrides = TINY[family] if args.tiny else {}
        wrapper, cfg = build(torch, family, mod, device, args.seed, overrides)
        model, scale = wrapper.model, wrapper.scale
        cfg = {**cfg, "decoder_dim": model.decoder.dim}  # Wan2.2: WanVAE_'s dec_dim default
        report["configs"][family] = cfg
        print(f"# {family} cfg={cfg} params={sum(p.numel() for p in model.parameters()) / 1e6:.1f}M",
              flush=True)

        for i, (name, _, op, full, tiny, dtype) in enumerate(fam_rows):
            shape = tiny if args.tiny else full
            x = make_input(torch, op, shape, args.seed + 1 + i, device)
            call = model.encode if op == "encode" else model.decode
            if dtype == "bf16":
                ctx = lambda: torch.amp.autocast(device.type, dtype=torch.bfloat16)
            else:
                ctx = contextlib.nullcontext

            def fn(call=call, x=x, ctx=ctx):
                with ctx():
                    return call(x, scale)

            times, out_shape, finite, mem = time_call(torch, fn, args.warmup, args.reps, cuda)
            row = {"name": name, "family": family, "op": op, "shape": list(shape),
                   "dtype": dtype, "median_ms": round(statistics.median(times), 3),
                   "min_ms": round(min(times), 3), "reps": args.reps,
                   "out_shape": list(out_shape), "finite": finite, **mem}
            report["rows"].append(row)
            line = (f"{name:24} {str(list(shape)):22} {dtype:5} {row['median_ms']:10.3f} "
                    f"{row['min_ms']:10.3f} {str(mem.get('peak_mib', '-')):>9}  "
                    f"{list(out_shape)}{'' if finite else '  NON-FINITE'}")
            lines.append(line)
            print(line, flush=True)
            del x
        del wrapper, model, scale
        if cuda:
            torch.cuda.empty_cache()

    print()
    print(header)
    print("\n".join(lines))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1) + "\n")
        print(f"# wrote {args.json}")


if __name__ == "__main__":
    main()
