"""``python -m tools.compare A B --out OUT``: compare two LeRobot datasets, write report.html and compare.json."""

from __future__ import annotations

import argparse
import logging
import sys

from schemas.errors import InputError


def _box(text: str) -> tuple[list[float], list[float]]:
    values = [float(v) for v in text.split(",")]
    if len(values) != 6:
        raise argparse.ArgumentTypeError("expected xmin,ymin,zmin,xmax,ymax,zmax (metres, camera frame)")
    return values[:3], values[3:]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.compare", description=__doc__)
    parser.add_argument("a", help="dataset A: a local LeRobot dataset root or a hub repo id (owner/name)")
    parser.add_argument("b", help="dataset B: same forms as A")
    parser.add_argument("--out", required=True, help="output folder (report.html, compare.json, figures/)")
    parser.add_argument("--max-frames", type=int, default=400,
                        help="frames per side decoded for image/depth statistics (default 400)")
    parser.add_argument("--max-episodes", type=int, default=None,
                        help="read at most this many episodes per side, evenly spread (default: all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--permutations", type=int, default=20,
                        help="relabellings per classifier test for its interval and p-value (default 20)")
    parser.add_argument("--label-a", default=None)
    parser.add_argument("--label-b", default=None)
    parser.add_argument("--workspace", type=_box, default=None,
                        help="depth workspace box xmin,ymin,zmin,xmax,ymax,zmax in m (default: from TCP positions)")
    parser.add_argument("--no-report", action="store_true", help="write compare.json only")
    parser.add_argument("--debug", action="store_true", help="tracebacks and debug logging")
    args = parser.parse_args(argv)
    # Our progress lines at INFO; LeRobot's own INFO chatter (one line per decoded video) only with --debug.
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING, format="%(message)s")
    logging.getLogger("compare").setLevel(logging.DEBUG if args.debug else logging.INFO)
    from tools.compare.core import compare_datasets
    from tools.compare.report import differing

    try:
        res = compare_datasets(args.a, args.b, args.out, max_frames=args.max_frames, max_episodes=args.max_episodes,
                               seed=args.seed, label_a=args.label_a, label_b=args.label_b,
                               report=not args.no_report, workspace=args.workspace,
                               permutations=args.permutations)
    except InputError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2

    def fmt(key: str) -> str:
        acc, ci = res.get(f"c2st_{key}_acc"), res.get(f"c2st_{key}_ci95")
        return f"{acc:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]" if acc is not None else "n/a"

    print(f"C2ST accuracy (0.5 = indistinguishable): image {fmt('image')}, depth {fmt('depth')}, "
          f"state {fmt('state')}, action {fmt('action')}")
    diff = differing(res)
    for row in diff[:3]:
        w1n = row["w1_norm"]
        print(f"  most different: {row['feature']} / {row['dim']}: W1 {row['w1']:.4g}"
              + (f" ({w1n:.2f} sigma)" if w1n is not None else ""))
    if res["top_distances"] and not diff:
        print("  no dimension differs (W1 = 0 in every dimension compared)")
    if res["schema"]["differences"]:
        print("  schema: " + "; ".join(res["schema"]["differences"][:5]))
    print(f"wrote {args.out}/compare.json" + (f" and {res['report']}" if res.get("report") else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
