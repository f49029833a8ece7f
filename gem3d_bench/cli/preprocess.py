"""``gem3d-bench preprocess``: a dataset folder in, a sharded resumable Parquet dataset out."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from . import UserError


def _split_list(s: str | None) -> list[str] | None:
    return [x.strip() for x in s.split(",") if x.strip()] if s else None


# --store NAME: the storage options it sets on the enabled stages (before --set, which may override them)
STORE_PROFILES = {"full": {},
                  "training": {"watertight": {"store_mesh": False}, "dense": {"store_normals": False}}}


def build_raw_config(*, dataset: str, root: str, splits=None, categories=None, split=None, metadata=None,
                     category=None, stages=None, config_file=None, sets=(), seed=None, shard_size=None,
                     workers=None, timeout=None, max_memory_mb=None, executor=None, ray_address=None,
                     ship_inputs=None, strict_splits=None, uids=None, licenses=None, store=None) -> dict:
    from ..pipelines.config import set_by_path

    from ..common.config import read_config_file, require_table

    raw: dict = read_config_file(config_file) if config_file else {}
    ds = raw["dataset"] = require_table(raw.get("dataset"), "dataset")
    ds.update({"kind": dataset, "root": str(Path(root).resolve())})
    for k, v in [("splits", str(Path(splits).resolve()) if splits else None), ("categories", _split_list(categories)),
                 ("split", _split_list(split)), ("metadata", str(Path(metadata).resolve()) if metadata else None),
                 ("category", category), ("strict_splits", strict_splits or None),
                 ("uids", str(Path(uids).resolve()) if uids else None), ("licenses", _split_list(licenses))]:
        if v is not None:  # (an unset flag keeps what the config file says)
            ds[k] = v
    if stages:
        raw["stages"] = {name: raw.get("stages", {}).get(name, {}) if isinstance(raw.get("stages"), dict) else {}
                         for name in _split_list(stages)}
    if seed is not None:
        raw["seed"] = seed
    if shard_size is not None:
        raw["shard_size"] = shard_size
    runner = raw["runner"] = require_table(raw.get("runner"), "runner")
    if ray_address is not None and executor is None and runner.get("executor", "ray") == "ray":
        executor = "ray"  # an address only makes sense for the ray executor
    for k, v in [("workers", workers), ("timeout", timeout), ("max_memory_mb", max_memory_mb),
                 ("executor", executor), ("address", ray_address), ("ship_inputs", ship_inputs)]:
        if v is not None:
            runner[k] = v
    if store is not None:
        if store not in STORE_PROFILES:
            raise UserError(f"--store must be one of {', '.join(STORE_PROFILES)}, got {store!r}")
        if STORE_PROFILES[store]:
            if not isinstance(raw.get("stages"), dict):
                from ..pipelines.config import default_stage_names

                names = raw["stages"] if isinstance(raw.get("stages"), (list, tuple)) else default_stage_names()
                raw["stages"] = {n: {} for n in names}
            for name, opts in STORE_PROFILES[store].items():
                if name in raw["stages"]:  # (a stage not enabled stays off)
                    raw["stages"][name] = {**require_table(raw["stages"][name], f"stages.{name}"), **opts}
    for s in sets:
        if "=" not in s:
            raise UserError(f"--set expects KEY=VALUE, got {s!r}")
        k, v = s.split("=", 1)
        if "stages" in k and "stages" not in raw:
            from ..pipelines.config import default_stage_names

            raw["stages"] = {n: {} for n in default_stage_names()}
        parts = k.strip().split(".")
        if (len(parts) >= 3 and parts[0] == "stages" and isinstance(raw.get("stages"), dict)
                and parts[1] not in raw["stages"]):
            # setting a key must not switch on a stage that --stages (or the config file) leaves out
            raise UserError(f"--set {s.strip()}: stage {parts[1]!r} is not enabled (stages: "
                            f"{', '.join(raw['stages'])}); add it to --stages or drop this --set")
        set_by_path(raw, k.strip(), v.strip())
    return raw


def missing_from_disk_line(missing: dict[str, int], verbose: bool) -> str:
    """One line about split-list entries without a model on disk: a count, per split with ``verbose``.

    Normal for a subset root (the lists name every ShapeNet model), so by default it is one number.
    """
    total = sum(int(v) for v in missing.values())
    if verbose:
        per = ", ".join(f"{k} {int(v)}" for k, v in sorted(missing.items()))
        return f"split entries with no model on disk: {total} ({per}; not fatal)"
    return f"split entries with no model on disk: {total} (not fatal; --verbose shows them per split)"


def _list(cfg, strict: bool):
    from ..datasets import list_dataset

    ds = cfg.dataset
    return list_dataset(ds.kind, ds.root, **ds.reader_options(), strict_splits=strict)


def _listing_warnings(listing, console) -> None:
    """Dry run: what the listing left out or had to decide (a real run prints these in its summary)."""
    from rich.markup import escape

    from ..datasets.shapenet import split_overlap_line

    if listing.broken_links:
        console.print(f"[yellow]warning[/yellow]: {len(listing.broken_links)} broken symlink(s), not listed, e.g. "
                      + escape("; ".join(f"{p} ({why})" for p, why in listing.broken_links[:3])), soft_wrap=True)
    if listing.split_overlap_models:
        console.print("[yellow]warning[/yellow]: " + escape(split_overlap_line(
            listing.split_overlap_models, listing.split_overlaps, listing.split_overlap_examples)), soft_wrap=True)


def dataset_license_counts(out) -> dict[str, int]:
    """{licence: shapes} of the dataset in ``out`` (``unknown`` = none); {} where it has no shapes."""
    from ..datasets.licenses import license_counts
    from ..store.reader import open_dataset

    ds = open_dataset(out)
    if not len(ds) or "license" not in ds.columns:
        return {}
    col = ds.shapes(columns=["license"])["license"]
    return license_counts(col.where(col.notna(), None).tolist())


def print_summary(summary, console, manifest, verbose: bool = False, licenses: dict | None = None) -> None:
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=f"preprocess → {escape(summary.out)}", show_header=True)
    t.add_column("")
    t.add_column("value", justify="right")
    t.add_row("shapes listed", str(summary.total))
    t.add_row("processed ok (this run)", str(summary.ok))
    t.add_row("failed (this run)", str(summary.failed))
    t.add_row("already done (resumed)", str(summary.skipped))
    if summary.stage_actions:  # an incremental update (stage fingerprints)
        acts = summary.stage_actions
        t.add_row("stages recomputed", ", ".join(k for k, a in acts.items() if a == "run") or "none")
        t.add_row("stages kept", ", ".join(k for k, a in acts.items() if a != "run") or "none")
    if summary.retried:
        t.add_row("retried failures (--retry-failed)", str(summary.retried))
    if summary.unreadable_folders:
        t.add_row("unreadable folders (not listed)", str(len(summary.unreadable_folders)))
    if summary.broken_links:
        t.add_row("broken symlinks (not listed)", str(len(summary.broken_links)))
    if summary.split_overlap_models:
        t.add_row("models in two splits (kept in the held-out one)", str(summary.split_overlap_models))
    t.add_row("in dataset: shapes / failures",
              f"{manifest['counts'].get('shapes', 0)} / {manifest['counts'].get('failures', 0)}")
    t.add_row("workers", str(summary.workers))
    if summary.nodes:
        t.add_row("ray nodes (shapes each)", ", ".join(f"{k[:8]}: {v}" for k, v in sorted(summary.nodes.items())))
    t.add_row("wall time", f"{summary.wall_seconds:.1f} s ({summary.shapes_per_second:.2f} shapes/s)")
    console.print(t)
    if summary.failed_by_stage:
        ft = Table(title="failures by stage")
        ft.add_column("stage")
        ft.add_column("count", justify="right")
        for k, v in sorted(summary.failed_by_stage.items()):
            ft.add_row(escape(k), str(v))
        console.print(ft)
    if summary.seconds_by_stage:
        st = Table(title="seconds per stage")
        for c in ("stage", "median", "mean", "max", "total"):
            st.add_column(c, justify="right" if c != "stage" else "left")
        for k, v in summary.seconds_by_stage.items():
            st.add_row(k, f"{v['median']:.3f}", f"{v['mean']:.3f}", f"{v['max']:.3f}", f"{v['total']:.1f}")
        console.print(st)
    for note in summary.notes:
        if note.startswith("--licenses"):
            console.print(escape(note), soft_wrap=True)
    if licenses and set(licenses) != {"unknown"}:
        console.print("licences in the dataset: " + escape(", ".join(f"{k} {v}" for k, v in licenses.items())),
                      soft_wrap=True)
    if summary.missing_from_disk:
        console.print(missing_from_disk_line(summary.missing_from_disk, verbose), soft_wrap=True)
    for path, why in summary.unreadable_folders[:10]:
        console.print(f"[yellow]warning[/yellow]: folder could not be read, its meshes are not listed: "
                      f"{escape(path)} ({escape(why)})")
    if summary.unreadable_folders:
        console.print(f"[yellow]warning[/yellow]: {len(summary.unreadable_folders)} unreadable folder(s) in total")
    for path, why in summary.broken_links[:10]:
        console.print(f"[yellow]warning[/yellow]: symlink leads nowhere, not listed: {escape(path)} ({escape(why)})")
    if summary.broken_links:
        console.print(f"[yellow]warning[/yellow]: {len(summary.broken_links)} broken symlink(s) in total")
    if summary.split_overlap_models:
        from ..datasets.shapenet import split_overlap_line

        console.print("[yellow]warning[/yellow]: " + escape(split_overlap_line(
            summary.split_overlap_models, summary.split_overlaps, summary.split_overlap_examples)) +
            " (--strict-splits refuses such lists)", soft_wrap=True)
    for name in summary.rebuilt_shards:
        console.print(f"rebuilt shard {escape(name)} (it could not be read)")


def register(app: typer.Typer) -> None:
    @app.command()
    def preprocess(
        dataset: str = typer.Option(..., help="shapenet | thingi10k | folder | objaverse"),
        root: str = typer.Option(..., help="dataset root folder"),
        out: str = typer.Option(..., help="output dataset folder"),
        splits: Optional[str] = typer.Option(None, help="ShapeNet: folder of <synset>/{train,val,test}.lst"),
        categories: Optional[str] = typer.Option(None, help="ShapeNet: comma list of names or synset ids"),
        split: Optional[str] = typer.Option(None, help="ShapeNet: comma list of splits to keep"),
        metadata: Optional[str] = typer.Option(None, help="Thingi10K metadata folder / folder metadata.csv / "
                                               "objaverse: an Objaverse-XL annotation table (.parquet, .csv)"),
        uids: Optional[str] = typer.Option(None, "--uids", help="objaverse: file of uids to keep, one a line"),
        licenses: Optional[str] = typer.Option(None, "--licenses",
                                               help="keep only these licences: comma list of SPDX-like names or "
                                                    "patterns, !PATTERN drops (e.g. '!*-NC-*,!*-SA-*'); "
                                                    "'unknown' = no licence"),
        category: Optional[str] = typer.Option(None, help="folder: one category for every shape"),
        stages: Optional[str] = typer.Option(None, help="comma list of stages (default: all)"),
        config: Optional[str] = typer.Option(None, help="JSON or TOML config file"),
        set_: list[str] = typer.Option([], "--set", help="override, e.g. stages.watertight.resolution=128"),
        store: Optional[str] = typer.Option(None, "--store",
                                            help="full (default) | training: no mesh_vertices / mesh_faces / "
                                                 "dense_normals, which the model never reads (sets "
                                                 "stages.watertight.store_mesh and stages.dense.store_normals "
                                                 "to false; score recon then refuses the dataset)"),
        seed: Optional[int] = typer.Option(None, help="run seed (per-shape seeds derive from it)"),
        shard_size: Optional[int] = typer.Option(None, help="shapes per Parquet shard"),
        workers: Optional[int] = typer.Option(None, help="worker processes (default: cores)"),
        timeout: Optional[float] = typer.Option(None, help="seconds per shape before it fails"),
        max_memory_mb: Optional[int] = typer.Option(None, help="per-worker memory cap (MB)"),
        executor: Optional[str] = typer.Option(None, help="local | inline | ray"),
        ray_address: Optional[str] = typer.Option(None, "--ray-address",
                                                  help="Ray cluster address host:port or auto (implies "
                                                       "--executor ray; default: RAY_ADDRESS, else a local cluster)"),
        ship_inputs: Optional[bool] = typer.Option(None, "--ship-inputs/--no-ship-inputs",
                                                   help="ray: send each source file's bytes with its task "
                                                        "(workers cannot see the input folder)"),
        overwrite: bool = typer.Option(False, help="replace a dataset made with another config (or a corrupt one)"),
        retry_failed: bool = typer.Option(False, "--retry-failed",
                                          help="re-run the shapes whose failure is retryable (timeout, memory "
                                               "cap, crashed worker); permanent failures are kept"),
        dry_run: bool = typer.Option(False, help="print the resolved config and the shape count, then stop"),
        json_out: bool = typer.Option(False, "--json", help="machine-readable summary on stdout"),
        verbose: bool = typer.Option(False, "--verbose", help="also list split entries with no model on disk "
                                     "per split"),
        strict_splits: bool = typer.Option(False, "--strict-splits",
                                           help="ShapeNet: refuse split lists that name a model in two splits "
                                                "(default: count them and keep each in the most held-out "
                                                "split, test > val > train)"),
    ):
        """Preprocess a dataset into sharded Parquet (resumable: re-run the same command to finish)."""
        from rich.console import Console

        from ..pipelines.config import resolve_config
        from ..pipelines.runner import run_preprocess
        from ..store.manifest import read_manifest

        err = Console(stderr=True)
        raw = build_raw_config(dataset=dataset, root=root, splits=splits, categories=categories, split=split,
                               metadata=metadata, category=category, stages=stages, config_file=config,
                               sets=set_, seed=seed, shard_size=shard_size, workers=workers, timeout=timeout,
                               max_memory_mb=max_memory_mb, executor=executor, ray_address=ray_address,
                               ship_inputs=ship_inputs, strict_splits=strict_splits, uids=uids,
                               licenses=licenses, store=store)
        cfg = resolve_config(raw)
        err.print("[bold]resolved config[/bold] (hash " + cfg.hash() + ")")
        err.print_json(json.dumps(cfg.to_dict()))
        if dry_run:
            from ..pipelines.runner import plan_preprocess

            listing = _list(cfg, cfg.dataset.strict_splits)
            _listing_warnings(listing, err)
            plan = plan_preprocess(cfg, out)
            if json_out:
                print(json.dumps({"config": cfg.to_dict(), "config_hash": cfg.hash(), "shapes": len(listing.sources),
                                  "plan": plan}))
                return
            print(f"{len(listing.sources)} shapes would be processed" if plan["mode"] == "new" else
                  f"{len(listing.sources)} shapes listed; {out}: {plan['mode']}")
            if plan["mode"] == "refused":
                print(f"refused: {plan['reason']}")
            for st, d in plan["stages"].items():
                verb = {"run": "runs for", "restore": "kept, rebuilt from its columns for",
                        "replay": "kept, re-run (its output is not stored) for", "copy": "kept for"}[d["action"]]
                print(f"  {st:<11} {plan['fingerprints'][st]}  {verb} {d['shapes']} shapes")
            return
        if cfg.dataset.strict_splits:
            _list(cfg, True)  # refuse before --out is created (the runner lists again; only with the flag)
        summary = run_preprocess(cfg, out, overwrite=overwrite, retry_failed=retry_failed)
        manifest = read_manifest(Path(out))
        lic = dataset_license_counts(out)
        print_summary(summary, err, manifest, verbose, licenses=lic)
        if json_out:
            d = summary.to_dict()
            d["config_hash"] = manifest["config_hash"]
            d["counts"] = manifest["counts"]
            d["licenses"] = lic
            sys.stdout.write(json.dumps(d, indent=1) + "\n")
