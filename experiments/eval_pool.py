"""Many settings of ``evaluate.py`` at once, over a pool of worker processes (one CPU each).

The (setting, seed) trials are dealt to ``--workers`` processes seed-major (seed 0 of every
setting, then seed 1, ...), so a run cut by ``--deadline`` still has about as many seeds of
each setting. Each worker is pinned to one CPU (not with ``--no-pin``: workers sharing a GPU,
whose compiles would otherwise run on one CPU each) and runs its trials one after another through
``evaluate.main`` (its compiled programs are reused from trial to trial and setting to setting),
logging them to ``<out>/<setting>/w<k>/trials.jsonl``; a worker starts no trial after the
deadline. At the end the workers' logs of each setting are merged into
``<out>/<setting>/trials.jsonl`` and summarised there (``evaluate.py --report-only``: summary.md,
summary.json, curves.png). A rerun with the same ``--out`` resumes: finished trials are kept.

    python experiments/eval_pool.py --settings default,mug_visible --seeds 20 --workers 2 \\
        --out /tmp/pool
    python experiments/eval_pool.py --settings default --seeds 4 --workers 2 --out /tmp/p \\
        -- --quick          # arguments after -- go to every evaluate.py call

Extra ``evaluate.py`` arguments (after ``--``) apply to every setting; ``--setting``,
``--first-seed``, ``--seeds`` and ``--out`` are the pool's.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence

HERE = pathlib.Path(__file__).resolve().parent
_OWN = ("--setting", "--first-seed", "--seeds", "--out", "--report-only")


def deal(settings: Sequence[str], seeds: Sequence[int], workers: int, *,
         done: Mapping[str, set[int]] | None = None) -> list[list[tuple]]:
    """``workers`` lists of ``(setting, seed)``, dealt seed-major round robin; the seeds of
    ``done[setting]`` (an earlier run's finished trials) are left out before dealing, so a
    resumed run spreads what is left over every worker."""
    done = done or {}
    items = [(s, seed) for seed in seeds for s in settings if seed not in done.get(s, set())]
    return [items[k::workers] for k in range(workers)]


def _parse(argv: Sequence[str] | None) -> tuple[argparse.Namespace, list[str]]:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--settings", required=True,
                    help="comma-separated evaluate.py settings (see evaluate.SETTINGS)")
    ap.add_argument("--seeds", type=int, default=20, help="seeds 0..N-1 per setting")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--seed-list", default=None,
                    help="comma-separated seeds instead of --first-seed/--seeds (say, the "
                         "seeds an earlier run failed)")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 1),
                    help="worker processes, one CPU each (default: all CPUs but one)")
    ap.add_argument("--no-pin", action="store_true",
                    help="leave the workers unpinned: for workers sharing a GPU, whose XLA "
                         "compiles (minutes for the prior at the accelerator sizes) would "
                         "otherwise run on one CPU each")
    ap.add_argument("--cpu-offset", type=int, default=0,
                    help="worker k runs on CPU (offset + k) mod #CPUs: pools run side by side")
    ap.add_argument("--deadline", type=float, default=None,
                    help="seconds after which no worker starts another trial (default: none)")
    ap.add_argument("--out", required=True, help="results folder (one subfolder per setting)")
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--items", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--t0", type=float, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    clash = [a for a in extra if a.split("=")[0] in _OWN]
    if clash:
        ap.error(f"{clash[0]} is set by the pool; leave it out of the arguments after --")
    sys.path.insert(0, str(HERE))
    import evaluate

    names = [s for s in args.settings.split(",") if s]
    unknown = [s for s in names if s not in evaluate.SETTINGS]
    if not names or unknown:
        ap.error(f"--settings: unknown {unknown or 'none given'}; choose from "
                 f"{', '.join(evaluate.SETTINGS)}")
    if args.seeds < 1 or args.first_seed < 0 or args.workers < 1:
        ap.error("--seeds and --workers must be >= 1, --first-seed >= 0")
    if args.seed_list is None:
        args.seed_values = list(range(args.first_seed, args.first_seed + args.seeds))
    else:
        try:
            args.seed_values = sorted({int(x) for x in args.seed_list.split(",") if x.strip()})
        except ValueError:
            ap.error(f"--seed-list: comma-separated integers, got {args.seed_list!r}")
        if not args.seed_values or min(args.seed_values) < 0:
            ap.error(f"--seed-list: one or more seeds >= 0, got {args.seed_list!r}")
    args.names = names
    return args, extra


def _worker(args: argparse.Namespace, extra: list[str]) -> int:
    """Run this worker's trials in this process, pinned to one CPU."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if cpus and not args.no_pin:
        os.sched_setaffinity(0, {cpus[(args.cpu_offset + args.worker) % len(cpus)]})
    sys.path.insert(0, str(HERE))
    import evaluate

    out = pathlib.Path(args.out)
    for item in filter(None, args.items.split(",")):
        setting, seed = item.split(":")
        if int(seed) in finished_seeds(out, setting):
            continue  # logged by an earlier run's worker (the dealing may differ)
        if args.deadline is not None and time.time() - args.t0 > args.deadline:
            print(f"[worker {args.worker}] deadline: {item} and later not started", flush=True)
            break
        rc = evaluate.main(["--setting", setting, "--first-seed", seed, "--seeds", "1",
                            "--out", str(out / setting / f"w{args.worker}"), "--no-figures",
                            "--no-progress", *extra])
        print(f"[worker {args.worker}] {setting} seed {seed}: rc={rc} at "
              f"{time.time() - args.t0:.0f} s", flush=True)
    return 0


def finished_seeds(out: pathlib.Path, setting: str) -> set[int]:
    """Seeds of ``setting`` already in any worker's log or the merged log under ``out``."""
    folder = out / setting
    done: set[int] = set()
    for path in [folder / "trials.jsonl", *sorted(folder.glob("w*/trials.jsonl"))]:
        if path.is_file():
            for line in path.read_text().splitlines():
                if line.strip():
                    done.add(int(json.loads(line)["params"]["seed"]))
    return done


def merge(out: pathlib.Path, setting: str) -> int:
    """Merge the workers' logs of ``setting`` into ``out/setting/trials.jsonl``; the count."""
    seen: dict[str, str] = {}
    folder = out / setting
    target = folder / "trials.jsonl"
    for path in [target, *sorted(folder.glob("w*/trials.jsonl"))]:
        if not path.is_file():
            continue
        for line in path.read_text().splitlines():
            if line.strip():
                seen.setdefault(json.loads(line)["trial_id"], line)
    if seen:
        from nbpe.io import atomic_write_text

        atomic_write_text(target, "".join(v + "\n" for v in seen.values()))
    return len(seen)


def main(argv: Sequence[str] | None = None) -> int:
    args, extra = _parse(argv)
    if args.worker is not None:
        return _worker(args, extra)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = args.seed_values
    t0 = time.time()
    procs = []
    done = {s: finished_seeds(out, s) for s in args.names}
    for k, items in enumerate(deal(args.names, seeds, args.workers, done=done)):
        if not items:
            continue
        cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--settings",
               args.settings, "--out", str(out), "--worker", str(k), "--t0", str(t0),
               "--cpu-offset", str(args.cpu_offset), *(["--no-pin"] if args.no_pin else []),
               "--items", ",".join(f"{s}:{seed}" for s, seed in items)]
        if args.deadline is not None:
            cmd += ["--deadline", str(args.deadline)]
        log = open(out / f"worker{k}.log", "a")  # noqa: SIM115 (closed below)
        procs.append((subprocess.Popen([*cmd, "--", *extra], stdout=log,
                                       stderr=subprocess.STDOUT), log))
    print(f"eval_pool: {len(procs)} workers, {len(args.names)} settings x {len(seeds)} seeds; "
          f"logs in {out}/worker*.log", flush=True)
    failed = 0
    for proc, log in procs:
        failed += proc.wait() != 0
        log.close()
    print(f"eval_pool: workers done in {time.time() - t0:.0f} s ({failed} failed)", flush=True)
    sys.path.insert(0, str(HERE))
    import evaluate

    for setting in args.names:
        n = merge(out, setting)
        print(f"eval_pool: {setting}: {n} trials", flush=True)
        if n:
            evaluate.main(["--setting", setting, "--out", str(out / setting), "--report-only",
                           *extra])
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
