"""Command line: ``airexo-adapt adapt | push | bench`` (the installed console script; ``python -m
pipeline`` is the same program).

Bad input (``schemas.errors.InputError``) and errors of the environment (a read-only or full disk,
a permission denied: :func:`environment_error`) are one line on stderr and exit code 2; ``--debug``
shows the traceback instead. Anything else is a bug and keeps its traceback (exit code 1).
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pipeline.cache import DEFAULT_MAX_GB
from pipeline.version import project_version
from schemas.errors import InputError

PROG = "airexo-adapt"
EXIT_INPUT_ERROR = 2
EXIT_INTERRUPTED = 130
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")

ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG,
                                errno.ENAMETOOLONG, errno.EMFILE, errno.ENFILE, errno.EIO})
"""OSErrors that say the machine cannot do what was asked (not that our code is wrong)."""
_ENVIRONMENT_TEXT = tuple(os.strerror(e) for e in sorted(ENVIRONMENT_ERRNOS))


def environment_error(exc: BaseException) -> bool:
    """Whether ``exc`` is a filesystem/OS condition (disk full, read-only, permission), not a bug.

    Libraries that wrap the OS error without its errno (pyarrow, ffmpeg) are recognised by the
    standard message text.
    """
    if not isinstance(exc, OSError):
        return False
    if exc.errno in ENVIRONMENT_ERRNOS:
        return True
    text = str(exc)
    return exc.errno is None and any(t in text for t in _ENVIRONMENT_TEXT)


def environment_message(exc: OSError) -> str:
    """One line for an environment error: the path and the OS's reason."""
    reason = exc.strerror or str(exc).splitlines()[0]
    where = exc.filename
    return f"{where}: {reason}" if where else reason


class _VersionAction(argparse.Action):
    """``--version``: computed only when asked (it may call git)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, **kwargs: Any) -> None:
        super().__init__(option_strings, dest=dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        print(f"{PROG} {project_version()}")
        parser.exit(0)


def _stage_list(values: Sequence[str] | None) -> tuple[str, ...]:
    """``--stages a b`` and ``--stages a,b`` alike."""
    out: list[str] = []
    for v in values or ():
        out += [s.strip() for s in v.split(",") if s.strip()]
    return tuple(out)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Turn AirExo-2 exoskeleton recordings (MCAP) into a LeRobot v3 dataset. "
                    "(`python -m pipeline` is the same command.)",
    )
    parser.add_argument("--version", action=_VersionAction, help="print the version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="{adapt,push,bench}")

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true",
                        help="tracebacks for input errors too, and debug logging")
    common.add_argument("--log-level", type=str.upper, choices=LOG_LEVELS, default=None, metavar="LEVEL",
                        help="logging level: debug, info, warning (default) or error; --debug implies debug")

    a = sub.add_parser("adapt", parents=[common], help="convert a dataset folder into a LeRobot dataset",
                       description="Convert DATASET (dataset.yaml, calibration.yaml, recordings/*.mcap) into "
                                   "the LeRobot dataset OUT. Stage outputs are cached, so a rerun only "
                                   "recomputes what changed.")
    a.add_argument("dataset", type=Path, metavar="DATASET", help="the dataset folder (inputs are never modified)")
    a.add_argument("out", type=Path, metavar="OUT", help="the LeRobot dataset to write (a new directory)")
    a.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of a local dask cluster (default: one per core; 0: synchronous, "
                        "in this process, for debugging)")
    a.add_argument("--scheduler", metavar="ADDR",
                   help="use a running dask.distributed scheduler (e.g. tcp://host:8786); workers must see "
                        "DATASET and the cache dir at the same paths")
    a.add_argument("--overwrite", action="store_true", help="replace OUT if it exists (only once the new one is done)")
    a.add_argument("--stages", action="extend", nargs="+", metavar="STAGE",
                   help="recompute these stages and everything downstream, ignoring the cache "
                        "(scan, ingest, encoder_to_pose, visual, filter)")
    a.add_argument("--from-stage", metavar="STAGE", help="recompute from STAGE on (same as --stages STAGE)")
    a.add_argument("--salvage", action="store_true", help="convert what precedes damage in truncated/corrupt files")
    a.add_argument("--repo-id", metavar="ID", help="the dataset's repo id (default: local/<OUT name>)")
    a.add_argument("--cache-dir", type=Path, metavar="DIR",
                   help="stage cache (default: .airexo-cache next to OUT, so never inside DATASET; a cache "
                        "inside DATASET is refused)")
    a.add_argument("--no-cache", action="store_true", help="keep stage outputs only for this run")
    a.add_argument("--cache-max-gb", type=float, default=None, metavar="GB",
                   help="at the end of a run, evict the least recently used entries of other runs until the "
                        f"stage cache fits in GB (default {DEFAULT_MAX_GB:g}; this run's entries are always kept; "
                        "inf: no limit)")
    a.add_argument("--visual", choices=("passthrough", "adapt"), default="adapt",
                   help="visual stage: adapt (default; stages.visual: human and exoskeleton removed, robot "
                        "rendered in with a z-test, depth adapted) or passthrough (recorded frames, for ablations)")
    a.add_argument("--quiet", action="store_true", help="no progress lines, no summary")
    a.add_argument("--calibration", type=Path, metavar="FILE",
                   help="calibration.yaml to use instead of DATASET/calibration.yaml (e.g. from `make calibrate`)")
    a.add_argument("--visual-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a visual-adaptor option (dataset.yaml `visual:` section), e.g. refine=mask-only, "
                        "masks.segmenter=mediapipe, depth.denoise=true; repeatable")
    a.add_argument("--no-qa", action="store_true", help="skip the per-episode QA videos and contact sheets")
    a.add_argument("--shard-episodes", type=int, default=None, metavar="N",
                   help="workers write shard datasets of N episodes, merged with LeRobot's aggregation (0: two "
                        "shards per worker; default: one in-order writer in this process, which keeps LeRobot "
                        "and torch out of the workers)")

    p = sub.add_parser("push", parents=[common], help="upload a converted dataset to the Hugging Face Hub",
                       description="Upload DATASET_DIR with LeRobot's push_to_hub (needs a Hub token: "
                                   "`huggingface-cli login` or HF_TOKEN).")
    p.add_argument("dataset_dir", type=Path, metavar="DATASET_DIR")
    p.add_argument("repo", metavar="REPO", help="the Hub dataset repo, user/name")
    p.add_argument("--private", action="store_true", help="create the repo as private")
    p.add_argument("--branch", help="push to this branch")

    b = sub.add_parser("bench", parents=[common], help="time the pipeline on a dataset folder",
                       description="One full run and one decode + write floor run on DATASET, in temporary "
                                   "directories, with a cold cache; reports frames/s per stage, end to end and "
                                   "for the floor, and peak RSS (this process and its children).")
    b.add_argument("dataset", type=Path, metavar="DATASET")
    b.add_argument("--workers", type=int, default=None, metavar="N", help="as for adapt (default: one per core)")
    b.add_argument("--json", type=Path, default=Path("outputs") / "bench.json", metavar="PATH",
                   help="where to write the results (default: outputs/bench.json)")
    b.add_argument("--visual", choices=("passthrough", "adapt"), default="adapt")
    b.add_argument("--salvage", action="store_true")
    b.add_argument("--no-scaling", action="store_true",
                   help="skip the 1- vs 2-worker run (scaling: one more full run)")
    b.add_argument("--long-episode", nargs=2, type=Path, default=None, metavar=("SHORT", "LONG"),
                   help="also the worker peak RSS of a long episode over a 30-s one: two one-episode folders "
                        "from `python -m tools.sample --long-minutes 0.5 / 10` (long_episode_rss_ratio)")
    return parser


def _adapt(args: argparse.Namespace) -> int:
    from pipeline.run import AdaptOptions, adapt

    opts = AdaptOptions(
        workers=args.workers, scheduler=args.scheduler, overwrite=args.overwrite, salvage=args.salvage,
        repo_id=args.repo_id, stages=_stage_list(args.stages), from_stage=args.from_stage,
        cache_dir=args.cache_dir, use_cache=not args.no_cache, visual=args.visual, quiet=args.quiet,
        qa=not args.no_qa, visual_options=tuple(args.visual_set), calibration=args.calibration,
        cache_max_gb=args.cache_max_gb, shard_episodes=args.shard_episodes,
    )
    if args.workers is not None and args.workers < 0:
        raise InputError(f"expected 0 or more, got {args.workers}", key="--workers")
    if args.shard_episodes is not None and args.shard_episodes < 0:
        raise InputError(f"expected 0 or more, got {args.shard_episodes}", key="--shard-episodes")
    if args.cache_max_gb is not None and not args.cache_max_gb >= 0:  # NaN too
        raise InputError(f"expected 0 or more, got {args.cache_max_gb}", key="--cache-max-gb")
    adapt(args.dataset, args.out, opts, log=sys.stderr)  # today's stderr (a default arg binds the import's)
    return 0


def _push(args: argparse.Namespace) -> int:
    from pipeline.hub import push

    files = push(args.dataset_dir, args.repo, private=args.private, branch=args.branch)
    print(f"pushed {len(files)} files to https://huggingface.co/datasets/{args.repo}", file=sys.stderr)
    return 0


def _bench(args: argparse.Namespace) -> int:
    from pipeline.bench import bench

    result = bench(args.dataset, workers=args.workers, json_path=args.json, visual=args.visual,
                   salvage=args.salvage, scaling=False if args.no_scaling else None,
                   long_episode=tuple(args.long_episode) if args.long_episode else None)
    print(result.text(), file=sys.stderr)
    return 0


def _one_line(text: str) -> str:
    """Messages are one line, whatever a library put in them."""
    return " ".join(text.split())


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    level = "DEBUG" if args.debug else (args.log_level or "WARNING")
    logging.basicConfig(level=getattr(logging, level), format="%(levelname)s %(name)s: %(message)s")
    if args.debug or args.log_level:  # asked for: also when a library (or a test harness) configured logging
        logging.getLogger().setLevel(getattr(logging, level))
    handler = {"adapt": _adapt, "push": _push, "bench": _bench}[args.command]
    try:
        return handler(args)
    except InputError as exc:
        if args.debug:
            raise
        print(f"error: {_one_line(str(exc))}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except OSError as exc:
        if args.debug or not environment_error(exc):
            raise
        print(f"error: {_one_line(environment_message(exc))}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except KeyboardInterrupt:
        if args.debug:
            raise
        print("interrupted; nothing was written", file=sys.stderr)
        return EXIT_INTERRUPTED
