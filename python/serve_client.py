"""Drive a Meta-World episode with a policy served by `vpdd serve`.

    python python/serve_client.py --url http://127.0.0.1:8000 --task door-open-v3 --seed 3

The protocol is HTTP + JSON (see crates/serve/src/lib.rs): GET /health says
how frames must look; POST /act takes the last frames (raw RGB, base64) and
the instruction and answers the planned actions. Needs only the standard
library and the simulator wrapper beside this file.
"""

import argparse, base64, json, sys, urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from metaworld_server import Server, _probe_gl  # noqa: E402


def call(url, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req) as r:
        return json.load(r)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--task", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=200)
    a = ap.parse_args()
    h = call(a.url + "/health")
    if a.task not in h["tasks"]:
        sys.exit(f"the served policy knows the tasks {sorted(h['tasks'])}, not {a.task}")
    _probe_gl()
    sim = Server(out=None)
    sim.make({"task": a.task, "cameras": h.get("cameras") or [h["camera"]], "size": h["frame_size"], "crop": h["view_crop"], "max_steps": a.max_steps, "seed": a.seed})
    header, frame = sim.reset({"seed": a.seed})
    frames, obs, plan, steps, decisions, success = [frame], header["obs"], [], 0, 0, False
    while steps < a.max_steps and not success:
        if not plan:
            body = {"instruction": h["tasks"][a.task], "frames": [base64.b64encode(f).decode() for f in frames[-h["clip_frames"]:]]}
            if h["proprio_dims"]:
                body["proprio"] = obs[: h["proprio_dims"]]
            plan = call(a.url + "/act", body)["plan"][: h["execute"]]
            decisions += 1
        header, frame = sim.step({"action": plan.pop(0)})
        frames, obs, steps, success = frames + [frame], header["obs"], steps + 1, header["success"]
    sim.close_env()
    print(f"{a.task}: {steps} steps, {decisions} decisions, success {success}")


if __name__ == "__main__":
    main()
