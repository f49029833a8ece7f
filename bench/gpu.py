"""One-call device bench: Chamfer / EMD pairs/s, paper-config training steps/s, sample seconds per shape.

Runs on a CUDA device when there is one (``--device auto``), else on CPU, and reports what it measured on
which device (the device's name is printed first). Every figure is timed in this run, after a warm-up:

1. Chamfer matrix of 2048-point clouds: ``metrics.pairwise.pairwise_chamfer`` with ``device=`` (blocked
   float64 brute force on the device), against the numba CPU kernel (``device=None``) timed in the same run;
2. approximate EMD (Fan et al.) of 2048-point pairs: ``metrics.emd.emd_approx_torch`` (dense, batched,
   float32 and float64) on the device, against the numba CPU kernel (``pairwise_emd``) in the same run,
   with the relative difference of the values;
3. training steps/s of the ``paper`` networks (autoencoder, skeleton, latent): forward, backward and an AdamW
   step on synthetic batches of the paper's sizes (batch ``train.batch_size`` on a GPU; ``--batch`` on CPU,
   default 2) — the networks' own cost, without data loading (bench/model.py times the loop with data);
4. ``sample`` seconds per shape with untrained ``paper`` networks: skeleton diffusion, latent diffusion,
   latent decoding (Heun steps as ``sample``: ``--skeleton-steps``/``--latent-steps``, default 100/50 on a GPU
   and 4/4 on CPU, where the per-step seconds are printed to scale by) and envelope meshing at
   ``--resolution`` with ``--bound-dirs`` (untrained weights: the field may hold no surface; that is reported,
   its time kept).

``--quick`` (what tests/test_bench_gpu.py runs): small clouds and the ``tiny`` networks, a few seconds on CPU.
``--json`` prints one JSON line per figure. Run: .venv/bin/python bench/gpu.py [--device cuda] [--quick]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gem3d_bench.metrics.emd import emd_approx_torch  # noqa: E402
from gem3d_bench.metrics.pairwise import pairwise_chamfer, pairwise_emd  # noqa: E402


def emit(args, name: str, **vals) -> None:
    vals = {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in vals.items()}
    if args.json:
        print(json.dumps({"bench": "gpu", "figure": name, **vals}), flush=True)
    else:
        print(f"{name:44s} " + "  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                          for k, v in vals.items()), flush=True)


def sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def timed(fn, dev, reps: int = 1):
    """Seconds per call after one warm-up call, and the last result."""
    out = fn()
    sync(dev)
    t0 = time.perf_counter()
    for _ in range(reps):
        out = fn()
    sync(dev)
    return (time.perf_counter() - t0) / reps, out


def clouds(k: int, n: int, seed: int) -> np.ndarray:
    """k clouds of n points on random ellipsoid-like surfaces in [-0.5, 0.5]^3 (shape-like spread)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(k, n, 3))
    v /= np.linalg.norm(v, axis=2, keepdims=True)
    return v * rng.uniform(0.15, 0.45, (k, 1, 3))


def bench_metrics(args, dev) -> None:
    n = 256 if args.quick else 2048
    k = 4 if args.quick else (64 if dev.type == "cuda" else 8)
    S, R = clouds(k, n, 0), clouds(k, n, 1)
    t_dev, d_dev = timed(lambda: pairwise_chamfer(S, R, convention="3ds2vs", device=dev), dev)
    t_cpu, d_cpu = timed(lambda: pairwise_chamfer(S, R, convention="3ds2vs"), torch.device("cpu"))
    emit(args, f"chamfer matrix {k}x{k}, {n} pts", device=str(dev), torch_pairs_per_s=k * k / t_dev,
         numba_cpu_pairs_per_s=k * k / t_cpu, torch_vs_numba=t_cpu / t_dev,
         max_rel_diff=float(np.max(np.abs(d_dev - d_cpu) / d_cpu)))
    b = 2 if args.quick else (16 if dev.type == "cuda" else 2)
    x, y = clouds(b, n, 2), clouds(b, n, 3)
    t_cpu, e_cpu = timed(lambda: np.diag(pairwise_emd(x, y, method="approx")), torch.device("cpu"))
    row = {"device": str(dev), "numba_cpu_pairs_per_s": b / t_cpu}
    for name, dt in (("float64", torch.float64), ("float32", torch.float32)):
        t_dev, e_dev = timed(lambda: emd_approx_torch(x, y, device=dev, dtype=dt), dev)
        row[f"torch_{name}_pairs_per_s"] = b / t_dev
        row[f"torch_{name}_max_rel_diff"] = float(np.max(np.abs(e_dev - e_cpu) / e_cpu))
    emit(args, f"approx EMD, {b} pairs of {n} pts", **row)


def _paper_batch(kind: str, model, spec, b: int, dev, g):
    """Synthetic inputs of the config's sizes → a loss function of the model."""
    d = spec.data
    if kind == "autoencoder":
        q = d.num_rays + 2 * d.num_pairs
        surface = (torch.rand(b, d.num_surface, 3, generator=g) - 0.5).to(dev)
        medial = (torch.rand(b, d.num_medial, 3, generator=g) * 0.5 - 0.25).to(dev)
        idx = torch.randint(0, d.num_medial, (b, q), generator=g).to(dev)
        dirs = torch.nn.functional.normalize(torch.randn(b, q, 3, generator=g), dim=-1).to(dev)
        target = torch.rand(b, q, generator=g).to(dev)
        return lambda: (model(surface, medial, idx, dirs) - target).abs().mean()
    c = 3 if kind == "skeleton" else int(model.model.proj_in.in_features)
    x = torch.randn(b, d.num_medial, c, generator=g).to(dev)
    sigma = (torch.rand(b, generator=g) + 0.1).to(dev)
    cat = torch.zeros(b, dtype=torch.long, device=dev)
    kw = {"skeleton": (torch.rand(b, d.num_medial, 3, generator=g) - 0.5).to(dev)} if kind == "latent" else {}
    return lambda: (model(x, sigma, cat, **kw) - x).square().mean()


def bench_training(args, dev, config: str) -> None:
    from gem3d_bench.model import build
    from gem3d_bench.model.runconfig import resolve_run_config

    for kind in ("autoencoder", "skeleton", "latent"):
        spec = resolve_run_config(kind, config)
        b = args.batch or (spec.train.batch_size if dev.type == "cuda" else 2)
        model = build(kind, config).to(dev)
        model.train()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        loss_fn = _paper_batch(kind, model, spec, b, dev, torch.Generator().manual_seed(0))

        def step():
            loss = loss_fn()
            loss.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
            return loss

        reps = 1 if args.quick else 3
        sec, _ = timed(step, dev, reps)
        emit(args, f"{config} {kind} training step", device=str(dev), batch=b, steps_per_s=1.0 / sec,
             seconds_per_step=sec, params=sum(p.numel() for p in model.parameters()))
        del model


def bench_sample(args, dev, config: str) -> None:
    from gem3d_bench.model import build
    from gem3d_bench.model.diffusion import EDMSettings, heun_sample
    from gem3d_bench.model.generate import decode_mesh

    cpu = dev.type != "cuda"
    s_steps = args.skeleton_steps or (2 if args.quick else 4 if cpu else 100)
    l_steps = args.latent_steps or (2 if args.quick else 4 if cpu else 50)
    res = args.resolution or (32 if args.quick else 128)
    bound_dirs = args.bound_dirs or (32 if args.quick else 1000)
    n = 256 if args.quick else 2048
    torch.manual_seed(0)
    skel = build("skeleton", config).to(dev).eval()
    lat = build("latent", config).to(dev).eval()
    ae = build("autoencoder", config).to(dev).eval()
    cat = torch.zeros(1, dtype=torch.long, device=dev)
    g = torch.Generator().manual_seed(0)
    c = int(lat.model.proj_in.in_features)
    with torch.no_grad():
        sync(dev)
        t0 = time.perf_counter()
        sk = heun_sample(skel, (1, n, 3), EDMSettings(sigma_data=float(getattr(skel, "sigma_data", 1.0)),
                                                      num_steps=s_steps),
                         noise=torch.randn(1, n, 3, generator=g).to(dev), category=cat)
        sync(dev)
        t1 = time.perf_counter()
        zs = heun_sample(lat, (1, n, c), EDMSettings(sigma_data=float(getattr(lat, "sigma_data", 1.0)),
                                                     num_steps=l_steps),
                         noise=torch.randn(1, n, c, generator=g).to(dev), category=cat,
                         skeleton=sk.float())
        z = lat.latent_encoder.decode(zs.float())
        sync(dev)
        t2 = time.perf_counter()
    sk = sk.float().clamp(-0.5, 0.5)
    note = "mesh"
    try:
        mesh = decode_mesh(ae.decoder, sk[0], z[0].float(), resolution=res, num_dirs=bound_dirs)
        if mesh is None:
            note = "no surface (untrained weights)"
    except ValueError as e:  # an untrained field may hold no surface
        note = f"no surface (untrained weights): {str(e)[:60]}"
    sync(dev)
    t3 = time.perf_counter()
    emit(args, f"{config} sample, 1 shape of {n} points", device=str(dev), seconds_per_shape=t3 - t0,
         skeleton_steps=s_steps, skeleton_seconds_per_step=(t1 - t0) / s_steps, latent_steps=l_steps,
         latent_seconds_per_step=(t2 - t1) / l_steps, meshing_seconds=t3 - t2, resolution=res,
         bound_dirs=bound_dirs, meshing=note)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="auto", help="auto (cuda when available) | cpu | cuda | cuda:I")
    ap.add_argument("--quick", action="store_true", help="small sizes and the tiny networks (the test)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--batch", type=int, default=None,
                    help="training batch (default: the config's on a GPU, 2 on CPU)")
    ap.add_argument("--skeleton-steps", type=int, default=None)
    ap.add_argument("--latent-steps", type=int, default=None)
    ap.add_argument("--resolution", type=int, default=None, help="meshing grid (default 128; quick 32)")
    ap.add_argument("--bound-dirs", type=int, default=None, help="meshing bound directions (default 1000, as "
                                                                 "sample; quick 32)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--only", default="metrics,training,sample", help="comma list of parts to run")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    name = args.device
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"--device {args.device}: torch sees no CUDA device here")
    label = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU, {torch.get_num_threads()} torch threads"
    emit(args, "device", device=str(dev), device_name=label, torch=torch.__version__)
    config = "tiny" if args.quick else "paper"
    parts = set(args.only.split(","))
    if "metrics" in parts:
        bench_metrics(args, dev)
    if "training" in parts:
        bench_training(args, dev, config)
    if "sample" in parts:
        bench_sample(args, dev, config)


if __name__ == "__main__":
    main()
