"""Can a task's first actions be read linearly from the history clip's codes?

    .venv/bin/python python/probe_history.py --tokens runs/Zf/run/tokens --vqvae runs/Zf/run/vqvae

For each task and action dimension whose first actions vary between demos, a
ridge map from one history clip's inputs to the mean of the demo's first 10
action bins is fitted on all demos but one (a left-out demo's shifted copies
are left out with it) and scored on the left-out demo. It prints the
correlation of the left-out predictions with the truth over the unshifted
demos, for two inputs: the one-hot (place, code) of every token, and the
flattened code vectors that p_θ2's `history_input` reads (what
`action_model.history_readout` maps linearly). Clip 0 is the episode's first
(three blank frames and the first frame: the scene alone, the arm still at
its start); from clip 3 on the clip also shows the first actions' motion.

This is the check that separates "the scene is not in the tokens" from "p_θ2
does not learn to read it": the offline diagnostic (`vpdd eval offline`)
scores the policy itself against the scene-blind reference on the same
episodes' first 15 %.
"""

import argparse
import json
import struct
from pathlib import Path

import numpy as np

DTYPES = {"F32": np.float32, "U8": np.uint8, "U16": np.uint16, "I32": np.int32, "I64": np.int64, "F64": np.float64}


def load_safetensors(path):
    raw = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    out = {}
    for name, spec in header.items():
        if name == "__metadata__":
            continue
        start, end = spec["data_offsets"]
        out[name] = np.frombuffer(raw[8 + n + start : 8 + n + end], dtype=DTYPES[spec["dtype"]]).reshape(spec["shape"])
    return out


def left_out_correlations(x, y, groups, scored, lam):
    """Ridge (dual form, intercept by centring) fitted without each group in turn."""
    pred = np.zeros_like(y, dtype=np.float64)
    for g in np.unique(groups):
        train, test = groups != g, groups == g
        mean = y[train].mean(0)
        gram = x[train] @ x[train].T
        pred[test] = x[test] @ x[train].T @ np.linalg.solve(gram + lam * np.eye(len(gram)), y[train] - mean) + mean
    return [
        float(np.corrcoef(pred[scored][:, d], y[scored][:, d])[0, 1]) if y[scored][:, d].std() > 0 else float("nan")
        for d in range(y.shape[1])
    ]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tokens", required=True, help="a demo token dataset (vpdd vqvae encode, stride 1)")
    ap.add_argument("--vqvae", required=True, help="the VQ-VAE checkpoint folder that made it")
    ap.add_argument("--clips", default="0,3", help="which clips of each episode to probe from (comma-separated)")
    ap.add_argument("--steps", type=int, default=10, help="the first actions averaged into the target")
    ap.add_argument("--min-std", type=float, default=2.0, help="skip dimensions whose target varies less (bins)")
    args = ap.parse_args()
    meta_path = Path(args.tokens) / "tokens.json"
    if not meta_path.exists():
        raise SystemExit(f"{args.tokens} is not a token dataset (no tokens.json)")
    meta = json.loads(meta_path.read_text())
    if not meta.get("action_dims"):
        raise SystemExit(f"{args.tokens} has no actions: probe a demo token dataset")
    codebook = load_safetensors(Path(args.vqvae) / "vqvae.safetensors")["codebook.embeddings"]
    shards = [load_safetensors(Path(args.tokens) / f"tokens-{i:05d}.safetensors") for i in range(meta["shards"])]
    tasks = sorted({e["task"] for e in meta["episodes"]})
    print(f"{'task':16s} dim clip  one-hot  code vectors  (left-out correlation, unshifted demos)")
    for task in tasks:
        rows = [e for e in meta["episodes"] if e["task"] == task]
        y = np.array([shards[e["shard"]]["actions"][e["step_offset"] : e["step_offset"] + args.steps].mean(0) for e in rows])
        groups = np.array([e["source_episode"] for e in rows])
        scored = np.array([e.get("shift") is None for e in rows])
        for clip in [int(c) for c in args.clips.split(",")]:
            codes = np.array([shards[e["shard"]]["video"][e["clip_offset"] + clip] for e in rows]).astype(np.int64)
            places = codes.shape[1]
            onehot = np.zeros((len(codes), places * len(codebook)), np.float32)
            onehot[np.arange(len(codes))[:, None], np.arange(places) * len(codebook) + codes] = 1.0
            vectors = codebook[codes].reshape(len(codes), -1)
            vectors = vectors / np.sqrt((vectors**2).sum(1, keepdims=True).mean())
            a = left_out_correlations(onehot, y, groups, scored, 10.0)
            b = left_out_correlations(vectors, y, groups, scored, 1e-3)
            for d in range(y.shape[1]):
                if y[scored][:, d].std() >= args.min_std:
                    print(f"{task:16s} {'xyzg'[d] if d < 4 else d:>3} {clip:4d} {a[d]:+8.2f} {b[d]:+13.2f}")


if __name__ == "__main__":
    main()
