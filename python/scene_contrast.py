"""How much of what tells one demo's scene from another's survives the VQ-VAE?

    .venv/bin/python python/scene_contrast.py --vqvae runs/T1/run/vqvae --data runs/T1/run/demos \
        --episodes reach-v3=80-99 button-press-v3=0-19

For each group of demos of one task, the first clip of every episode is
encoded and decoded (`vpdd vqvae decode --clips 1`). The task's start pose
is the same in every demo, so the median of the group's first frames is the
scene without what moves between demos (the goal, the object); the pixels
where one demo's frame differs from that median by more than --threshold
(summed over RGB, 0-255 each) are its goal or object. It prints, per group,
how many such pixels a frame has and the decoded frame's difference from the
decoded median there, as a fraction of the original's: 1 keeps the goal as
rendered, 0 loses it. A goal the codes do not keep is one the policy cannot
read from the scene (compare `python/probe_history.py`, clip 0).
"""

import argparse
import subprocess
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

GAP = 2  # the decode strip's border around and between its tiles


def first_clip(vpdd, vqvae, data, episode, folder):
    """The last frame of an episode's first clip: (original, decoded), float RGB."""
    prefix = Path(folder) / f"e{episode}"
    done = subprocess.run(
        [vpdd, "--threads", "1", "vqvae", "decode", "--checkpoint", vqvae, "--data", data, "--episode", str(episode),
         "--clips", "1", "--scale", "1", "--out", str(prefix)],
        capture_output=True, text=True,
    )
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines() or ["no message"]
        raise SystemExit(f"scene_contrast: vpdd vqvae decode of episode {episode} failed: {lines[-1]}")
    strip = np.asarray(Image.open(f"{prefix}.png").convert("RGB")).astype(np.float64)
    size = strip.shape[0] - 2 * GAP  # one row (one clip) at --scale 1: the frame size
    tiles = (strip.shape[1] - GAP) // (size + GAP)  # the clip's frames, original then decoded
    tile = lambda k: strip[GAP : GAP + size, GAP + (size + GAP) * k : (size + GAP) * (k + 1)]
    return tile(tiles // 2 - 1), tile(tiles - 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vqvae", required=True, help="the VQ-VAE checkpoint folder")
    ap.add_argument("--data", required=True, help="an episode dataset (vpdd collect)")
    ap.add_argument("--episodes", nargs="+", required=True, help="NAME=FIRST-LAST: a group of one task's episodes")
    ap.add_argument("--threshold", type=float, default=90.0, help="RGB difference from the median that marks a pixel")
    ap.add_argument("--vpdd", default="target/release/vpdd")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        for group in args.episodes:
            try:
                name, span = group.split("=")
                first, last = (int(x) for x in span.split("-"))
            except ValueError:
                raise SystemExit(f"scene_contrast: --episodes `{group}` is not NAME=FIRST-LAST, e.g. reach-v3=80-99")
            pairs = [first_clip(args.vpdd, args.vqvae, args.data, e, folder) for e in range(first, last + 1)]
            original = np.stack([p[0] for p in pairs])
            decoded = np.stack([p[1] for p in pairs])
            median_o, median_d = np.median(original, 0), np.median(decoded, 0)
            pixels, kept = [], []
            for o, d in zip(original, decoded):
                diff_o = np.abs(o - median_o).sum(-1)
                diff_d = np.abs(d - median_d).sum(-1)
                mask = diff_o > args.threshold
                if mask.any():
                    pixels.append(mask.sum())
                    kept.append(diff_d[mask].mean() / diff_o[mask].mean())
            if not kept:
                print(f"{name}: no pixel differs from the median scene by more than {args.threshold}")
                continue
            pixels, kept = np.array(pixels), np.array(kept)
            print(
                f"{name}: {len(kept)} of {len(pairs)} demos; pixels that differ from the median scene "
                f"{pixels.mean():.1f} (min {pixels.min()}, max {pixels.max()}); decoded contrast there / "
                f"original {kept.mean():.2f} (min {kept.min():.2f}, max {kept.max():.2f})"
            )


if __name__ == "__main__":
    main()
