"""Run the mutation testing of the reference: ``python -m conformance.mutation.run [MODULE ...]``.

For each module of ``cosmic-ray.toml`` (or the ones named): a cosmic-ray session
``mutants/w<k>/<module>.sqlite`` made by ``cosmic-ray init``, cut down to the constants of the contract
by `restrict`, and executed by ``cosmic-ray exec``, whose test command (`select`) runs the golden
and bad-input tests of the mutated function. cosmic-ray mutates files in place, so each worker runs
in its own copy of the project (``mutants/w<k>/``, the tracked and untracked-but-not-ignored files,
with ``.pristine/reference/`` for `select` and ``.trace.json`` from `trace`); ``--workers`` copies
run side by side (default 2, this machine's cores). ``python -m conformance.mutation.report`` then
summarises the sessions; ``--recheck`` runs the survivors again after golden cases were added.
"""
from __future__ import annotations

import argparse
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import toml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
CONFIG = HERE / "cosmic-ray.toml"


def copy_project(dest: Path) -> None:
    if dest.exists():
        shutil.rmtree(dest)
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           check=True, capture_output=True).stdout.decode().split("\0")
    for name in filter(None, files):
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    shutil.copytree(dest / "reference", dest / ".pristine" / "reference")


def env() -> dict:
    bindir = str(Path(sys.executable).parent)
    return dict(os.environ, PATH=bindir + os.pathsep + os.environ.get("PATH", ""), OPENBLAS_NUM_THREADS="1",
                OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")


def trace(work: Path) -> None:
    """Which golden and bad-input tests call which reference function (`trace`), in `work`."""
    from .select import SUITE

    subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "conformance.mutation.trace",
                    *SUITE], cwd=work, check=True, stdout=subprocess.DEVNULL,
                   env=dict(env(), CONFORMANCE_PORT="reference", MUTATION_TRACE=str(work / ".trace.json")))


def session(work: Path, module: str, log, shard: tuple[int, int] | None = None) -> None:
    """One module's session in `work`; with ``shard = (k, n)``, only every n-th of its kept mutants
    (from the k-th on), the others marked skipped as run in another shard's session."""
    stem = Path(module).stem
    cfg = toml.load(CONFIG)
    cfg["cosmic-ray"]["module-path"] = [module]
    config, db = work / f"{stem}.toml", work / f"{stem}.sqlite"
    config.write_text(toml.dumps(cfg))
    db.unlink(missing_ok=True)
    t0 = time.time()
    for cmd in (["cosmic-ray", "init", config.name, db.name],
                [sys.executable, "-m", "conformance.mutation.restrict", db.name]):
        subprocess.run(cmd, cwd=work, check=True, env=env(), stdout=log, stderr=subprocess.STDOUT)
    if shard is not None:
        _shard(work / db.name, *shard)
    subprocess.run(["cosmic-ray", "exec", config.name, db.name], cwd=work, check=True, env=env(), stdout=log,
                   stderr=subprocess.STDOUT)
    (work / f"{stem}.seconds").write_text(f"{time.time() - t0:.0f}\n")
    print(f"{work.name}: {module} done in {time.time() - t0:.0f} s", flush=True)


def recheck(out: Path) -> int:
    """Run the survivors of the sessions in `out` again against the current suite (new golden cases).

    Valid while ``reference/`` is unchanged since the sessions were made (checked against each copy's
    ``.pristine``): a killed mutant stays killed when cases are only added, so only the survivors are
    run again, in fresh copies of the project."""
    import sqlite3

    t0 = time.time()
    for work in sorted(out.glob("w*")):
        for path in (ROOT / "reference").glob("*.py"):
            if path.read_text() != (work / ".pristine" / "reference" / path.name).read_text():
                raise SystemExit(f"reference/{path.name} changed since the run: run it afresh")
        keep = {p.name: p.read_bytes() for p in work.iterdir() if p.suffix in (".sqlite", ".toml", ".seconds")}
        copy_project(work)
        for name, data in keep.items():
            (work / name).write_bytes(data)
    trace(sorted(out.glob("w*"))[0])
    for work in sorted(out.glob("w*"))[1:]:
        shutil.copy2(sorted(out.glob("w*"))[0] / ".trace.json", work / ".trace.json")

    def worker(work: Path):
        with open(work / "run.log", "a") as log:
            for db in sorted(work.glob("*.sqlite")):
                con = sqlite3.connect(db)
                n = con.execute("delete from work_results where test_outcome = 'SURVIVED'").rowcount
                con.commit()
                con.close()
                if n:
                    subprocess.run(["cosmic-ray", "exec", db.with_suffix(".toml").name, db.name], cwd=work, check=True,
                                   env=env(), stdout=log, stderr=subprocess.STDOUT)
                    print(f"{work.name}: {db.stem}: {n} survivors run again", flush=True)

    _in_threads(worker, [(w,) for w in sorted(out.glob("w*"))])
    print(f"recheck: {time.time() - t0:.0f} s wall")
    return 0


def _in_threads(target, arguments) -> None:
    """`target(*args)` for each tuple of `arguments`, one thread each, and wait for all."""
    threads = [threading.Thread(target=target, args=args) for args in arguments]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def _shard(db: Path, k: int, n: int) -> None:
    from cosmic_ray.work_db import use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    with use_db(str(db)) as wdb:
        items = sorted(wdb.pending_work_items, key=lambda i: (i.mutations[0].start_pos, i.mutations[0].operator_name))
        for i, item in enumerate(items):
            if i % n != k:
                wdb.set_result(item.job_id, WorkResult(output=f"shard: run in shard {i % n} of {n}",
                                                       worker_outcome=WorkerOutcome.SKIPPED))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("modules", nargs="*", help="modules to mutate (default: cosmic-ray.toml's module-path)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "mutants")
    parser.add_argument("--shards", action="store_true",
                        help="split each module's mutants over the workers (one module at a time)")
    parser.add_argument("--recheck", action="store_true",
                        help="run the survivors of the sessions in --out again (after adding golden cases)")
    args = parser.parse_args(argv)
    args.out = args.out.resolve()
    if args.recheck:
        return recheck(args.out)
    modules = args.modules or toml.load(CONFIG)["cosmic-ray"]["module-path"]
    t0 = time.time()
    works = [args.out / f"w{k}" for k in range(args.workers)]
    for work in works:
        copy_project(work)
    trace(works[0])
    for work in works[1:]:
        shutil.copy2(works[0] / ".trace.json", work / ".trace.json")
    todo: queue.Queue = queue.Queue()
    for m in modules:
        todo.put(m)
    errors = []
    if args.shards:                                # each module split over the workers, one module at a time
        for module in modules:
            def one(k, work, module=module):
                with open(work / "run.log", "a") as log:
                    session(work, module, log, shard=(k, len(works)))
            _in_threads(one, list(enumerate(works)))
        print(f"mutation run: {len(modules)} modules in {time.time() - t0:.0f} s wall, {args.workers} shards each")
        return 0

    def worker(work: Path):
        with open(work / "run.log", "a") as log:
            while True:
                try:
                    module = todo.get_nowait()
                except queue.Empty:
                    return
                try:
                    session(work, module, log)
                except subprocess.CalledProcessError as exc:
                    errors.append(f"{module}: {exc}")

    threads = [threading.Thread(target=worker, args=(w,)) for w in works]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    print(f"mutation run: {len(modules)} modules in {time.time() - t0:.0f} s wall, {args.workers} workers")
    for e in errors:
        print("error:", e)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
