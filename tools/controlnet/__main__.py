"""``python -m tools.controlnet {train,tiny-base}``: see :mod:`controlnet`."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from schemas.errors import InputError


def _train_parser(sub: argparse._SubParsersAction) -> None:
    from tools.controlnet.train import TrainOptions

    p = sub.add_parser("train", help="train a ControlNet on robot play datasets")
    p.add_argument("play", nargs="+", help="play dataset folder(s) or .mcap files inside one")
    p.add_argument("--base", required=True, help="local Stable Diffusion 1.5 folder (diffusers layout)")
    p.add_argument("--out", required=True, help="output folder (checkpoints, controlnet/, train_log.jsonl)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --out")
    defaults = TrainOptions()
    for f in dataclasses.fields(TrainOptions):
        flag = "--" + f.name.replace("_", "-")
        value = getattr(defaults, f.name)
        if isinstance(value, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=value)
        else:
            p.add_argument(flag, type=type(value), default=value, help=f"default {value!r}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.controlnet", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _train_parser(sub)
    tiny = sub.add_parser("tiny-base", help="write a tiny random SD-shaped base model (CPU demos, tests)")
    tiny.add_argument("out")
    tiny.add_argument("--seed", type=int, default=0)
    b = sub.add_parser("bench", help="time and memory per refined frame (random weights, real architecture)")
    b.add_argument("--full-size", action="store_true", help="SD 1.5's architecture (else the tiny test models)")
    b.add_argument("--short-side", type=int, default=512)
    b.add_argument("--steps", type=int, default=2, help="denoising steps timed (extrapolated to 50)")
    b.add_argument("--batch", type=int, default=1)
    b.add_argument("--train", action="store_true", help="also time a training step (forward + backward + AdamW)")
    b.add_argument("--device", default="auto")
    b.add_argument("--dtype", default="auto")
    b.add_argument("--out", default="outputs/bench_refine.json")
    parser.add_argument("--debug", action="store_true", help="tracebacks for input errors")
    args = parser.parse_args(argv)
    try:
        if args.command == "bench":
            from tools.controlnet.bench import main as bench_main

            return bench_main(args)
        if args.command == "tiny-base":
            from render.diffusion import tiny_models

            path = tiny_models(args.seed, conditioning_channels=None).save_base(args.out)
            print(f"wrote a tiny random base model to {path} (not a real Stable Diffusion: for demos and tests)")
            return 0
        from tools.controlnet.train import TrainOptions, train_controlnet

        opts = TrainOptions(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainOptions)})
        train_controlnet(args.play, Path(args.base), Path(args.out), opts, resume=args.resume)
        return 0
    except InputError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
