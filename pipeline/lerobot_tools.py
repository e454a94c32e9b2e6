"""LeRobot's own tools on a converted dataset: a colour + state copy for built-in policies, the viewer.

A converted dataset has a 1-channel depth video next to the colour one. LeRobot's ACT and Diffusion
Policy take every VISUAL input feature and need 3-channel images of one shape, so they fail on it
("expected 3 channels" / "all image shapes must match"). Two ways around, both LeRobot-native:

* ``rgb-only SRC DST``: LeRobot's own ``remove_feature`` (what ``lerobot-edit-dataset --operation.type
  remove_feature`` runs) writes a copy without the depth feature(s); the videos are copied, not
  re-encoded, and the camera geometry in the colour feature's ``info`` stays. Any policy trains on it
  with no extra argument.
* ``input-features SRC``: prints the ``--policy.input_features=...`` argument that restricts a policy to
  the colour image and ``observation.state`` on the dataset as it is (no copy).

``train {act,diffusion} SRC`` does the first (once; again when SRC changes) and runs ``lerobot-train``
with the few settings a CPU-only, offline machine needs (no ImageNet download, no hub).

``viz SRC --episode K --out DIR`` runs ``lerobot-dataset-viz`` to save a rerun ``.rrd`` recording of one
episode (colour, depth, state, action), to open with ``rerun FILE.rrd``.

    python -m pipeline.lerobot_tools rgb-only outputs/sample outputs/sample_rgb
    python -m pipeline.lerobot_tools input-features outputs/sample
    python -m pipeline.lerobot_tools train act outputs/sample --steps 1000 -- --batch_size=8
    python -m pipeline.lerobot_tools viz outputs/sample --episode 0 --out outputs/viz
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from schemas.features import KEY_STATE

logger = logging.getLogger(__name__)

#: Our files next to LeRobot's that its dataset tools do not copy; kept for provenance.
PROVENANCE_FILES = ("meta/airexo.json",)


def _info(root: str | Path) -> dict[str, Any]:
    path = Path(root) / "meta" / "info.json"
    if not path.exists():
        raise FileNotFoundError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    return json.loads(path.read_text())


def _channels(feature: dict[str, Any]) -> int | None:
    """Channels of an image/video feature, whatever its axis order (None if not an image)."""
    if feature.get("dtype") not in ("image", "video"):
        return None
    names = list(feature.get("names") or [])
    shape = list(feature["shape"])
    for axis in ("channels", "channel"):
        if axis in names:
            return int(shape[names.index(axis)])
    return int(shape[-1])


def depth_feature_keys(features: dict[str, dict[str, Any]]) -> list[str]:
    """The image/video features a colour-only policy cannot take: depth maps and other 1-channel images."""
    return [key for key, ft in features.items()
            if _channels(ft) is not None and ((ft.get("info") or {}).get("is_depth_map") or _channels(ft) != 3)]


def colour_feature_keys(features: dict[str, dict[str, Any]]) -> list[str]:
    """The 3-channel image/video features that are not depth maps."""
    skip = set(depth_feature_keys(features))
    return [key for key, ft in features.items() if _channels(ft) == 3 and key not in skip]


def default_repo_id(root: str | Path) -> str:
    """``local/<folder name>``: the repo id our make targets give a local dataset."""
    return f"local/{Path(root).resolve().name}"


def rgb_only(src: str | Path, dst: str | Path, *, repo_id: str | None = None, overwrite: bool = False) -> Path:
    """Write a copy of the dataset at ``src`` to ``dst`` without its depth feature(s), with LeRobot's tools.

    The colour video, state, joints and action stay bit for bit (videos are copied, not re-encoded);
    ``meta/airexo.json`` is copied for provenance. Raises ``FileExistsError`` when ``dst`` exists and
    ``overwrite`` is false, ``ValueError`` when ``src`` has no colour image.
    """
    from lerobot.datasets.dataset_tools import remove_feature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src, dst = Path(src), Path(dst)
    features = _info(src)["features"]
    if not colour_feature_keys(features):
        raise ValueError(f"{src}: no 3-channel colour image feature to keep")
    if dst.exists():
        if not overwrite:
            raise FileExistsError(f"{dst} exists (pass --overwrite to replace it)")
        if dst.resolve() == src.resolve():
            raise ValueError("the colour-only copy cannot replace its source")
    repo_id = repo_id or default_repo_id(dst)
    drop = depth_feature_keys(features)
    # Written next to dst and renamed into place: an interrupted copy never looks like a finished one
    # (``training_dataset`` trusts an existing copy whose info.json is newer than the source's).
    tmp = dst.with_name(dst.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        if drop:
            remove_feature(LeRobotDataset(default_repo_id(src), root=src), feature_names=drop, output_dir=tmp,
                           repo_id=repo_id)
        else:  # nothing to remove: LeRobot's tool refuses an empty list, a plain copy is the same dataset
            shutil.copytree(src, tmp)
        for rel in PROVENANCE_FILES:
            if (src / rel).exists() and not (tmp / rel).exists():
                shutil.copy2(src / rel, tmp / rel)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if dst.exists():
        shutil.rmtree(dst)
    tmp.rename(dst)
    logger.info("wrote %s without %s", dst, ", ".join(drop) or "nothing")
    return dst


def policy_input_features(root: str | Path) -> dict[str, dict[str, Any]]:
    """``input_features`` for a built-in policy on the dataset as it is: colour image(s) + ``observation.state``.

    Shapes are channel-first, as LeRobot's ``dataset_to_policy_features`` makes them.
    """
    from lerobot.utils.feature_utils import dataset_to_policy_features

    features = _info(root)["features"]
    keep = colour_feature_keys(features) + ([KEY_STATE] if KEY_STATE in features else [])
    # LeRobot's own mapping, so the shapes are exactly what lerobot-train would infer for these keys
    policy = dataset_to_policy_features({key: features[key] for key in keep})
    return {key: {"type": ft.type.value, "shape": [int(v) for v in ft.shape]} for key, ft in policy.items()}


def input_features_arg(root: str | Path) -> str:
    """The ``--policy.input_features=...`` argument of ``lerobot-train`` for colour + state (one token)."""
    return "--policy.input_features=" + json.dumps(policy_input_features(root), separators=(",", ":"))


#: Settings of LeRobot's built-in policies that must change to train offline on a CPU from scratch.
#: Both default to ImageNet ResNet-18 weights (a download); Diffusion Policy without them wants GroupNorm
#: (LeRobot's own advice for a backbone trained from scratch).
POLICY_DEFAULTS: dict[str, list[str]] = {
    "act": ["--policy.pretrained_backbone_weights=null"],
    "diffusion": ["--policy.pretrained_backbone_weights=null", "--policy.use_group_norm=true"],
}


def rgb_copy_path(src: str | Path) -> Path:
    """Where ``train`` keeps the colour + state copy of ``src``: ``<src>_rgb`` next to it."""
    src = Path(src)
    return src.with_name(src.name + "_rgb")


def training_dataset(src: str | Path) -> Path:
    """The dataset a colour-only policy trains on: ``src`` itself without depth, else its (fresh) ``_rgb`` copy."""
    src = Path(src)
    if not depth_feature_keys(_info(src)["features"]):
        return src
    dst = rgb_copy_path(src)
    info_src, info_dst = src / "meta" / "info.json", dst / "meta" / "info.json"
    # rebuilt when the source was converted again after the copy was made
    if not info_dst.exists() or info_dst.stat().st_mtime < info_src.stat().st_mtime:
        rgb_only(src, dst, overwrite=True)
    return dst


def train_args(policy: str, root: str | Path, *, steps: int = 1000, batch_size: int = 8, device: str = "cpu",
               output_dir: str | Path | None = None, extra: list[str] | None = None) -> list[str]:
    """``lerobot-train`` arguments for LeRobot's ``policy`` (act / diffusion) on the colour + state dataset ``root``.

    ``extra`` comes last, so it overrides any of ours (draccus keeps the last value given).
    """
    if policy not in POLICY_DEFAULTS:
        raise ValueError(f"unknown policy {policy!r}; expected one of {sorted(POLICY_DEFAULTS)}")
    args = [f"--policy.type={policy}", f"--dataset.repo_id={default_repo_id(root)}", f"--dataset.root={root}",
            f"--policy.device={device}", "--policy.push_to_hub=false", "--env_eval_freq=0", f"--steps={int(steps)}",
            f"--batch_size={int(batch_size)}", *POLICY_DEFAULTS[policy]]
    if output_dir is not None:
        args.append(f"--output_dir={output_dir}")
    return args + list(extra or [])


def train(policy: str, src: str | Path, *, steps: int = 1000, batch_size: int = 8, device: str = "cpu",
          output_dir: str | Path | None = None, extra: list[str] | None = None) -> int:
    """Train LeRobot's ``policy`` on the colour + state view of ``src`` with ``lerobot-train``; its exit code."""
    root = training_dataset(src)
    cmd = [str(Path(sys.executable).with_name("lerobot-train")),
           *train_args(policy, root, steps=steps, batch_size=batch_size, device=device, output_dir=output_dir,
                       extra=extra)]
    print("+ " + " ".join(cmd), flush=True)
    # offline unless the caller says otherwise: with a local --dataset.root nothing needs the hub
    env = {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1")}
    return subprocess.run(cmd, env=env).returncode


def viz_command(root: str | Path, episode: int, out_dir: str | Path, *, repo_id: str | None = None,
                executable: str | None = None) -> list[str]:
    """The ``lerobot-dataset-viz`` command that saves episode ``episode`` as ``out_dir/<repo>_episode_<k>.rrd``."""
    exe = executable or str(Path(sys.executable).with_name("lerobot-dataset-viz"))
    return [exe, "--repo-id", repo_id or default_repo_id(root), "--root", str(root),
            "--episode-index", str(int(episode)), "--save", "1", "--output-dir", str(out_dir),
            # in-process loading: worker processes buy nothing for one episode and cost seconds to start
            "--num-workers", "0"]


def rrd_path(root: str | Path, episode: int, out_dir: str | Path, repo_id: str | None = None) -> Path:
    """Where ``lerobot-dataset-viz --save 1`` writes the recording."""
    return Path(out_dir) / f"{(repo_id or default_repo_id(root)).replace('/', '_')}_episode_{int(episode)}.rrd"


def save_viz(root: str | Path, episode: int, out_dir: str | Path, *, repo_id: str | None = None) -> Path:
    """Run ``lerobot-dataset-viz`` to save one episode's rerun recording; returns the ``.rrd`` path."""
    info = _info(root)
    if not 0 <= int(episode) < int(info["total_episodes"]):
        raise ValueError(f"{root}: episode {episode} out of range (0..{int(info['total_episodes']) - 1})")
    cmd = viz_command(root, episode, out_dir, repo_id=repo_id)
    print("+ " + " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    path = rrd_path(root, episode, out_dir, repo_id)
    if not path.exists():
        raise RuntimeError(f"lerobot-dataset-viz finished but wrote no {path}")
    return path


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.lerobot_tools {rgb-only,input-features,train,viz} ...``."""
    parser = argparse.ArgumentParser(prog="python -m pipeline.lerobot_tools", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("rgb-only", help="copy a converted dataset without its depth feature (colour + state)")
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--repo-id", default=None, help="repo id of the copy (default local/<dst folder name>)")
    p.add_argument("--overwrite", action="store_true")
    p = sub.add_parser("input-features", help="print lerobot-train's --policy.input_features for colour + state")
    p.add_argument("src")
    p = sub.add_parser("train", help="lerobot-train a built-in policy on the colour + state view of a dataset")
    p.add_argument("policy", choices=sorted(POLICY_DEFAULTS))
    p.add_argument("src")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--device", default="cpu")
    p.add_argument("--output-dir", default=None, help="lerobot-train's --output_dir (default: its own)")
    p.epilog = "Arguments after -- go to lerobot-train unchanged (and override ours)."
    p = sub.add_parser("viz", help="save one episode as a rerun .rrd with lerobot-dataset-viz")
    p.add_argument("src")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--out", default="outputs/viz")
    p.add_argument("--repo-id", default=None)
    argv = list(sys.argv[1:] if argv is None else argv)
    # everything after "--" is lerobot-train's (argparse would mix its --flags with ours)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    args = parser.parse_args(argv[:argv.index("--")] if "--" in argv else argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        if args.cmd == "rgb-only":
            dst = rgb_only(args.src, args.dst, repo_id=args.repo_id, overwrite=args.overwrite)
            print(f"wrote {dst} (colour + state; train with --dataset.root={dst} "
                  f"--dataset.repo_id={args.repo_id or default_repo_id(dst)})")
        elif args.cmd == "input-features":
            print(input_features_arg(args.src))
        elif args.cmd == "train":
            return train(args.policy, args.src, steps=args.steps, batch_size=args.batch_size, device=args.device,
                         output_dir=args.output_dir, extra=extra)
        else:
            path = save_viz(args.src, args.episode, args.out, repo_id=args.repo_id)
            print(f"wrote {path} (open it with: rerun {path})")
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except subprocess.CalledProcessError as exc:
        print(f"error: lerobot-dataset-viz failed (exit {exc.returncode})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
