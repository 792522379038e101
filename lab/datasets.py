"""`estimate` on a partitioned Parquet dataset: a directory of Parquet files, flat or
hive-style (``robot=7/day=3/part-0.parquet``), estimated one file (a partition) at a time, in
this process or mapped over a dask.distributed cluster (``--dask``).

Each partition is estimated by ``estimate``'s own command on that one file
(``lab.commands.estimate.run`` with INPUT the partition and OUTPUT its place in -o DIR, the
same relative path), so every option means what it means for a single table, memory is bounded
by one partition (per worker), and the output files are the same bytes whichever path ran
them. Hive-style directory names are kept in the output's paths (the key columns stay out of
the rows, as Parquet readers expect of a hive dataset).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time
from pathlib import Path

from analysis.errors import InputError
from lab.progress import Progress

#: files in a dataset directory that are not partitions (Spark/Hadoop markers, metadata)
_SKIP_PREFIXES = (".", "_")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``estimate``'s options for a partitioned dataset."""
    p.add_argument("--dask", action="store_true",
                   help="INPUT a directory of Parquet files: map the partitions over a dask "
                   "cluster (a LocalCluster, or --scheduler), writing -o DIR")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="with --dask: a dask scheduler's address (default: a LocalCluster)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="with --dask and no --scheduler: LocalCluster worker processes "
                   "(default: the CPU count)")


def is_dataset(path: str | Path) -> bool:
    """A directory of Parquet files, not a run directory (which has start.json)."""
    p = Path(path)
    return p.is_dir() and not (p / "start.json").exists() and any(True for _ in partitions(p))


def partitions(root: Path) -> list[Path]:
    """The dataset's Parquet files under ``root``, in path order (markers and hidden files
    left out)."""
    out = []
    for f in sorted(root.rglob("*.parquet")):
        rel = f.relative_to(root).parts
        if f.is_file() and not any(part.startswith(_SKIP_PREFIXES) for part in rel):
            out.append(f)
    return out


def _partition_args(args: argparse.Namespace) -> dict:
    keep = {k: v for k, v in vars(args).items() if not k.startswith("_") and not callable(v)}
    keep.update(dask=False, scheduler=None, workers=None, force=True)
    return keep


def estimate_partition(run_one, options: dict, src: str, dst: str) -> dict:
    """Estimate one partition file into ``dst`` with ``run_one`` (``estimate``'s command, which
    passes its own ``run``: a module-level function, so a dask worker imports it by name); its
    row and ok counts, and its wall time. An InputError names the partition."""
    import pyarrow.parquet as pq

    from analysis.allocator import keep_freed_memory

    keep_freed_memory()         # in a dask worker this is the entry point (lab.cli.main's tuning)
    t0 = time.perf_counter()
    ns = argparse.Namespace(**{**options, "input": src, "output": dst})
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):      # a line a partition: summarised instead
            run_one(ns)
    except InputError as exc:
        raise InputError(f"partition {src}: {exc}") from None
    flags = pq.read_table(dst, columns=["est_flag"]).column("est_flag").to_pylist()
    return {"src": src, "rows": len(flags), "ok": sum(f == "ok" for f in flags),
            "wall_s": time.perf_counter() - t0}


def estimate_dataset(args: argparse.Namespace, run_one) -> int:
    """``estimate INPUT -o DIR`` for a dataset directory (see the module docstring), each
    partition estimated by ``run_one(namespace)`` (the estimate command's ``run``)."""
    from analysis.estimators import ESTIMATORS
    from analysis.models import ModelSet

    root = Path(args.input)
    if not root.is_dir():
        raise InputError(f"{root}: --dask needs a directory of Parquet files")
    files = partitions(root)
    if not files:
        raise InputError(f"{root}: no Parquet files in the directory")
    if args.output is None:
        raise InputError("a dataset's estimates are a dataset: give -o DIR")
    out = Path(args.output)
    if out.resolve() == root.resolve() or root.resolve() in out.resolve().parents:
        raise InputError("the output directory must not be inside the input dataset")
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not args.force)):
        raise InputError(f"{out}: exists (use --force to overwrite its partitions)")
    if args.method not in ESTIMATORS:
        raise InputError(f"unknown method {args.method!r}; choose from {', '.join(sorted(ESTIMATORS))}")
    if args.adc_ceiling is not None and not args.adc_ceiling > 0:
        raise InputError(f"--adc-ceiling must be > 0, got {args.adc_ceiling:g}")
    if not args.dask and (args.scheduler or args.workers):
        raise InputError("--scheduler and --workers go with --dask")
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    ModelSet.load(args.models)          # a bad models file: one message, not one a partition
    options = _partition_args(args)
    dsts = [out / f.relative_to(root) for f in files]
    for d in dsts:
        d.parent.mkdir(parents=True, exist_ok=True)
    say = Progress.for_args(args).line
    t0 = time.perf_counter()
    if args.dask:
        results = _on_cluster(run_one, options, files, dsts, args.scheduler, args.workers, say)
    else:
        results = []
        for k, (f, d) in enumerate(zip(files, dsts)):
            results.append(estimate_partition(run_one, options, str(f), str(d)))
            _progress(say, k + 1, len(files), results[-1])
    wall = time.perf_counter() - t0
    rows, ok = sum(r["rows"] for r in results), sum(r["ok"] for r in results)
    say(f"wrote {rows} rows in {len(files)} partitions to {out} ({ok} ok, {rows - ok} flagged; "
        f"{rows / wall:.0f} rows/s)")
    return 0


def _progress(say, k: int, n: int, r: dict) -> None:
    say(f"estimate: [{k}/{n}] {r['src']}: {r['rows']} rows, {r['wall_s']:.1f} s")


def _on_cluster(run_one, options: dict, files, dsts, scheduler, workers, say) -> list[dict]:
    from lab.study import connect

    client, cluster = connect(scheduler, workers)
    try:
        from dask.distributed import as_completed

        futs = client.map(estimate_partition, [run_one] * len(files), [options] * len(files),
                          [str(f) for f in files],
                          [str(d) for d in dsts], pure=False)
        results = []
        for fut in as_completed(futs):
            try:
                results.append(fut.result())
            except InputError:
                for f in futs:
                    f.cancel()
                raise
            _progress(say, len(results), len(files), results[-1])
        return results
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
