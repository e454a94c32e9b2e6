"""``python -m tools.sample --out DIR [--seed 0] [--episodes 3] [--short] [--mode recorded|teleop] [--hard]
[--reach] [--long-minutes M [--long-scale 0.5]]``."""

from __future__ import annotations

import argparse
import sys

from tools.sample.generate import generate_sample


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.sample",
                                     description="Write the synthetic AirExo-2 sample session and its ground truth.")
    parser.add_argument("--out", required=True, help="dataset folder to write (created; sample files replaced)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    parser.add_argument("--episodes", type=int, default=None, help="number of episodes (default 3, 2 with --short)")
    parser.add_argument("--short", action="store_true", help="~3 s pick-and-lift episodes (for tests)")
    parser.add_argument("--mode", choices=("recorded", "teleop"), default="recorded",
                        help="recorded: exoskeleton MCAP session (default); teleop: robot-domain LeRobot dataset")
    parser.add_argument("--ideal-encoders", action="store_true",
                        help="continuous encoder readings (no 12-bit ticks): for accuracy tests")
    parser.add_argument("--hard", action="store_true",
                        help="hard cases: a hand from the border, torso and head, loose sleeves, a pushed box, "
                             "scene-like skin and cloth colours, blur and flying depth pixels (see sample.hard)")
    parser.add_argument("--reach", action="store_true",
                        help="the reach task instead (RISE-2 learning proof): each arm picks its toy from a "
                             "randomised 3-D position, 36 short half-resolution episodes (see sample.reach_task)")
    parser.add_argument("--long-minutes", type=float, default=None, metavar="M",
                        help="instead: one episode of M minutes, a rendered ~3 s loop replayed with fresh stamps, "
                             "no ground truth (memory against episode length; see tools.sample.long_episode)")
    parser.add_argument("--long-scale", type=float, default=None, metavar="S",
                        help="image size of --long-minutes relative to 640x360 (default 0.5)")
    args = parser.parse_args(argv)
    if args.long_scale is not None and args.long_minutes is None:
        parser.error("--long-scale needs --long-minutes")
    if args.long_minutes is not None:
        from tools.sample.long_episode import LONG_IMAGE_SCALE, generate_long_episode

        scale = args.long_scale if args.long_scale is not None else LONG_IMAGE_SCALE
        summary = generate_long_episode(args.out, args.long_minutes, seed=args.seed, image_scale=scale)
    elif args.reach:
        from tools.sample.reach_task import DEFAULT_REACH_EPISODES, generate_reach_task

        summary = generate_reach_task(args.out, seed=args.seed, n_episodes=args.episodes or DEFAULT_REACH_EPISODES)
    else:
        summary = generate_sample(args.out, seed=args.seed, n_episodes=args.episodes, short=args.short, mode=args.mode,
                                  ideal_encoders=args.ideal_encoders, hard=args.hard)
    for ep in summary.episodes:
        print(f"episode {ep['index']}: {ep['source']}, {ep['frames']} frames, {ep['duration_s']} s, "
              f"task {ep['task']!r}")
    print(f"wrote {summary.out_dir} in {summary.seconds:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
