"""Speed of the GEM3D model package on this machine (CPU by default; ``--device cuda`` where one exists).

Prints, all measured in this run:

1. training steps/s of the ``tiny`` configs (autoencoder, skeleton, latent) through the real loop
   (data from the Parquet store) and the share of a step spent in data loading — the ratio of the loop's
   steps/s to the same steps fed from batches held in memory (for ``latent`` the loop's first steps fit the
   small VAE, cheaper than the diffusion steps the in-memory baseline times, so its ratio can exceed 1);
2. forward+backward seconds per batch of the ``paper`` configs (batch 2 on CPU; the autoencoder with
   512 medial points, 2048 surface points and 12,000 rays per shape, the released step's sizes);
3. the meshing bench (``bench/model_meshing.py --compare --decoder tiny --fast-dirs 250,100``; ``--quick``:
   the bench MLP, 250 directions): today's 128³ meshing path against the CPU path (``--meshing cpu``: the
   lazy field with the lower-bound skip, fewer bound directions), seconds per shape and agreement;
0. first, the tiny autoencoder's data path (items + collate) against its model step, with and without the
   decoded-row cache (issue 20).

``--json`` prints one machine-readable line per figure. ``--quick`` shortens every measurement.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def emit(args, name: str, **vals) -> None:
    if args.json:
        print(json.dumps({"bench": "model", "figure": name, **vals}))
    else:
        print(f"{name:48s} " + "  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                          for k, v in vals.items()))


def tiny_training(args, data: Path, tmp: Path) -> None:
    from torch.utils.data import default_collate

    from gem3d_bench.model.data import ShapeDataset, category_vocabulary
    from gem3d_bench.model.training import resolve_run_config, train
    from gem3d_bench.model.tasks import TASKS
    from gem3d_bench.model import build
    from gem3d_bench import open_dataset

    steps = 30 if args.quick else 100
    ae_run = None
    for kind in ("autoencoder", "skeleton", "latent"):
        sets = [f"train.steps={steps}", f"train.log_every={steps}", f"train.checkpoint_every={steps}"]
        t0 = time.perf_counter()
        s = train(kind, data, tmp / kind, config="tiny", overrides=sets, device=args.device, progress=False,
                  autoencoder=ae_run if kind == "latent" else None, log=lambda msg: None)
        loop_rate = steps / (time.perf_counter() - t0)
        if kind == "autoencoder":
            ae_run = tmp / kind
        # the same number of steps on batches held in memory (no store reads)
        spec = resolve_run_config(kind, "tiny")
        ctx = {"sigma_data": getattr(spec.network, "sigma_data", 1.0)}
        if kind == "latent":
            from gem3d_bench.model import checkpoints as ck

            ctx["autoencoder"] = ck.load_trained(ae_run, "autoencoder", args.device)[0]
        task = TASKS[kind](spec.data, device=torch.device(args.device), context=ctx)
        vocab = category_vocabulary(open_dataset(data), spec.network.num_categories) if kind != "autoencoder" \
            else None
        ds = ShapeDataset(data, kind, split="train", vocabulary=vocab, **task.dataset_options())
        batch = default_collate([ds[i % len(ds)] for i in range(spec.train.batch_size)])
        model = build(kind, spec.network).to(args.device)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        g = torch.Generator(device=args.device).manual_seed(0)
        step0 = spec.data.vae_steps if kind == "latent" else 0
        t0 = time.perf_counter()
        for i in range(steps):
            loss, _, _ = task.loss(model, batch, step0 + i, g)
            loss.backward()
            opt.step()
            opt.zero_grad()
        mem_rate = steps / (time.perf_counter() - t0)
        emit(args, f"tiny {kind} training", loop_steps_per_s=loop_rate, in_memory_steps_per_s=mem_rate,
             loop_vs_in_memory=loop_rate / mem_rate, params=s["num_parameters"])


def data_path_vs_step(args, data: Path) -> None:
    """Seconds per batch of the tiny autoencoder's data path (items + collate, as the loop builds them) against
    its model step (forward, backward, Adam) on the same batch, with and without the decoded-row cache of
    ``ShapeDataset`` (``ROW_CACHE_BYTES = 0``: every item re-reads its Parquet row group, as before)."""
    from torch.utils.data import default_collate

    import gem3d_bench.model.data as D
    from gem3d_bench.model import build
    from gem3d_bench.model.tasks import TASKS
    from gem3d_bench.model.training import resolve_run_config

    spec = resolve_run_config("autoencoder", "tiny")
    task = TASKS["autoencoder"](spec.data, device=torch.device(args.device))
    bs, n = spec.train.batch_size, (5 if args.quick else 20)
    model = build("autoencoder", spec.network).to(args.device)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    g = torch.Generator(device=args.device).manual_seed(0)
    keep = D.ROW_CACHE_BYTES
    times = {}
    for name, budget in (("no row cache", 0), ("row cache", keep)):
        D.ROW_CACHE_BYTES = budget
        try:
            ds = D.ShapeDataset(data, spec.data, seed=0)
            t0 = time.perf_counter()
            for s in range(n):
                ds.set_epoch(s)
                batch = default_collate([ds[(s * bs + i) % len(ds)] for i in range(bs)])
            times[name] = (time.perf_counter() - t0) / n
        finally:
            D.ROW_CACHE_BYTES = keep
    t0 = time.perf_counter()
    for s in range(n):
        loss, _, _ = task.loss(model, batch, s, g)
        loss.backward()
        opt.step()
        opt.zero_grad()
    step = (time.perf_counter() - t0) / n
    for name, t in times.items():
        emit(args, f"tiny autoencoder data path ({name})", data_s_per_batch=t, model_step_s=step,
             data_share=t / (t + step))
    emit(args, "tiny autoencoder data path speed-up", no_cache_over_cache=times["no row cache"] / times["row cache"])


def paper_forward_backward(args) -> None:
    from gem3d_bench.model import build

    reps = 1 if args.quick else 3
    b = 2
    g = torch.Generator().manual_seed(0)
    dev = args.device
    for kind in ("autoencoder", "skeleton", "latent"):
        model = build(kind, "paper").to(dev)
        if kind == "autoencoder":
            surface = torch.rand(b, 2048, 3, generator=g).to(dev) - 0.5
            medial = torch.rand(b, 512, 3, generator=g).to(dev) * 0.5 - 0.25
            idx = torch.randint(0, 512, (b, 12000), generator=g).to(dev)
            dirs = torch.nn.functional.normalize(torch.randn(b, 12000, 3, generator=g), dim=-1).to(dev)

            def run():
                return model(surface, medial, idx, dirs).mean()
        else:
            n = 2048 if kind == "latent" else 1024
            c = 256 if kind == "latent" else 3
            x = torch.randn(b, n, c, generator=g).to(dev)
            sigma = torch.rand(b, generator=g).to(dev) + 0.1
            cat = torch.zeros(b, dtype=torch.long, device=dev)
            skel = torch.rand(b, n, 3, generator=g).to(dev) - 0.5

            def run():
                kw = {"skeleton": skel} if kind == "latent" else {}
                return model(x, sigma, cat, **kw).square().mean()
        run().backward()  # warm-up
        t0 = time.perf_counter()
        for _ in range(reps):
            run().backward()
            model.zero_grad(set_to_none=True)
        if dev == "cuda":
            torch.cuda.synchronize()
        sec = (time.perf_counter() - t0) / reps
        emit(args, f"paper {kind} forward+backward (batch {b})", seconds=sec,
             params=sum(p.numel() for p in model.parameters()))
        del model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--skip-meshing", action="store_true")
    ap.add_argument("--only-data-path", action="store_true", help="only the data path vs model step figure")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from model_helpers import build_dataset

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        t0 = time.perf_counter()
        data = build_dataset(tmp)
        emit(args, "preprocess 6 procedural shapes", seconds=time.perf_counter() - t0)
        data_path_vs_step(args, data)
        if args.only_data_path:
            return
        tiny_training(args, data, tmp)
    paper_forward_backward(args)
    if not args.skip_meshing:
        # today's meshing path against the CPU path, same run (model_meshing --compare)
        cmd = [sys.executable, str(ROOT / "bench" / "model_meshing.py"), "--compare", "--threads", str(args.threads)] \
            + (["--decoder", "mlp", "--fast-dirs", "250"] if args.quick else
               ["--decoder", "tiny", "--fast-dirs", "250,100"]) + (["--json"] if args.json else [])
        subprocess.run(cmd, check=True)


if __name__ == "__main__":
    main()
