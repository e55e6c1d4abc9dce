"""Meta-World behind stdin/stdout, driven by the Rust client (crates/sim).

Protocol (one request at a time):
  request : one JSON object on one line of stdin, e.g.
            {"cmd": "make", "task": "reach-v3", "camera": "corner2", "size": 64, "crop": 0.54, "max_steps": 200}
            ("cameras": ["corner2", "corner"] instead of "camera": one view per camera;
             "shift": {"camera_degrees": 15} orbits every camera about the table's
             vertical axis, "shift": {"texture": true} gives the table the
             scene's metal wall texture: the paper's visual shifts)
            {"cmd": "reset", "seed": 3}
            {"cmd": "step", "action": [0.1, 0.0, -0.2, 1.0]}
            {"cmd": "step", "expert": true, "noise": 0.2}   (reply adds "expert_action", before the noise)
            {"cmd": "tasks"}
            {"cmd": "close"}
  reply   : one JSON object on one line of stdout, with "ok": true or
            "ok": false and "error"; when it has "frame_bytes": N, exactly N raw
            bytes follow the newline: an RGB frame, size × size × 3, u8,
            row-major, top row first; with several cameras their views stacked
            top to bottom in the order named ((views · size) × size × 3). With
            "crop" c < 1 each camera renders at round(size / c) and the centre
            size × size is kept.
Everything else the process prints goes to stderr, so stdout carries nothing
but the protocol.
"""

import json
import os
import sys
import traceback

os.environ.setdefault("MUJOCO_GL", "egl")

PROTOCOL_VERSION = 1


def _probe_gl():
    """EGL where it works, OSMesa otherwise (both render on the CPU here)."""
    import mujoco

    try:
        ctx = mujoco.GLContext(8, 8)
        ctx.make_current()
        ctx.free()
    except Exception:
        if os.environ["MUJOCO_GL"] == "egl":
            os.environ["MUJOCO_GL"] = "osmesa"
            import importlib

            importlib.reload(mujoco)


class Server:
    def __init__(self, out):
        self.out = out
        self.env = None
        self.policy = None
        self.renderer = None
        self.rng = None
        # Fault injection for tests: die like a crashed simulator after this many steps.
        self.die_after = int(os.environ.get("VPDD_SIM_DIE_AFTER_STEPS", "0"))
        # With it, the simulated crash closes its pipes and lingers this long
        # before exiting, as a dying process does on a loaded machine.
        self.linger = float(os.environ.get("VPDD_SIM_LINGER_SECONDS", "0"))
        self.steps_done = 0

    def reply(self, header, frame=None):
        if frame is not None:
            header["frame_bytes"] = len(frame)
        self.out.write(json.dumps(header).encode() + b"\n")
        if frame is not None:
            self.out.write(frame)
        self.out.flush()

    def tasks(self):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        return list(ALL_V3_ENVIRONMENTS.keys())

    def make(self, req):
        import mujoco
        import numpy as np
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
        from metaworld.policies import ENV_POLICY_MAP

        task = req["task"]
        crop = float(req.get("crop", 1.0))
        if not 0.05 <= crop <= 1.0:
            raise ValueError(f"crop must be in [0.05, 1], got {crop}")
        key = f"{task}-goal-observable"
        if key not in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
            raise ValueError(f"unknown task `{task}`; valid tasks: {', '.join(self.tasks())}")
        self.close_env()
        self.env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[key](seed=int(req.get("seed", 0)))
        self.env.max_path_length = int(req.get("max_steps", 500))
        self.policy = ENV_POLICY_MAP[task]()
        self.size = int(req.get("size", 64))
        # Rendering larger and keeping the centre is the official code's crop
        # (480 px, [110:370]) without its resize.
        self.render_size = max(self.size, int(round(self.size / crop)))
        self.cameras = req.get("cameras") or [req.get("camera", "corner2")]
        model = self.env.model
        for camera in self.cameras:
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
                names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
                raise ValueError(f"unknown camera `{camera}`; valid cameras: {', '.join(names)}")
        # The settings measured in DESIGN.md: without shadows, reflections and
        # multisampling a 64×64 frame costs ~6 ms on the CPU instead of ~90 ms.
        model.vis.quality.offsamples = 0
        model.vis.quality.shadowsize = 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.render_size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.render_size)
        self.apply_shift(model, req.get("shift") or {})
        self.renderer = mujoco.Renderer(model, self.render_size, self.render_size)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.rng = np.random.default_rng(int(req.get("seed", 0)))
        self.obs = None
        return {"ok": True, "task": task, "cameras": self.cameras, "size": self.size, "max_steps": self.env.max_path_length}

    # The table's centre in Meta-World's scenes: cameras orbit the vertical axis through it.
    PIVOT = (0.0, 0.6, 0.0)

    def apply_shift(self, model, shift):
        """Evaluation under a visual shift (the paper's shifted camera and
        table texture): edits the model before the renderer is made, so that
        every frame, the first included, shows it. The task's physics is
        untouched."""
        import mujoco
        import numpy as np

        unknown = set(shift) - {"camera_degrees", "texture"}
        if unknown:
            raise ValueError(f"unknown shift {sorted(unknown)}; a shift has camera_degrees and/or texture")
        degrees = float(shift.get("camera_degrees", 0.0))
        if not -90.0 <= degrees <= 90.0:
            raise ValueError(f"camera_degrees must be in [-90, 90], got {degrees}")
        if degrees:
            a = np.radians(degrees)
            rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
            yaw = np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)])
            pivot = np.array(self.PIVOT)
            for camera in self.cameras:
                c = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
                if model.cam_bodyid[c] != 0:
                    raise ValueError(f"camera `{camera}` rides on a body; a camera shift orbits cameras fixed in the world")
                model.cam_pos[c] = rot @ (model.cam_pos[c] - pivot) + pivot
                q = np.zeros(4)
                mujoco.mju_mulQuat(q, yaw, model.cam_quat[c].copy())
                model.cam_quat[c] = q
        if shift.get("texture"):
            table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "table_wood")
            metal = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, "T_wallmetal")
            if table < 0 or metal < 0:
                raise ValueError("this scene has no table_wood material or T_wallmetal texture to swap")
            model.mat_texid[table] = np.where(model.mat_texid[table] >= 0, metal, -1)

    def view(self, camera):
        self.renderer.update_scene(self.env.data, camera=camera)
        img = self.renderer.render()
        if camera.startswith("corner"):
            # the corner cameras come out upside down
            img = img[::-1, ::-1]
        if self.render_size != self.size:
            o = (self.render_size - self.size) // 2
            img = img[o : o + self.size, o : o + self.size]
        return img

    def frame(self):
        import numpy as np

        views = [self.view(camera) for camera in self.cameras]
        return np.ascontiguousarray(np.concatenate(views, axis=0), dtype=np.uint8).tobytes()

    def reset(self, req):
        import numpy as np

        self.need_env()
        seed = int(req.get("seed", 0))
        # A fresh random goal per seed, reproducibly (Meta-World draws it from
        # numpy's global generator when the goal is unfrozen).
        state = np.random.get_state()
        np.random.seed(seed)
        self.env._freeze_rand_vec = False
        self.obs, _ = self.env.reset()
        self.env._freeze_rand_vec = True
        np.random.set_state(state)
        self.rng = np.random.default_rng(seed)
        return {"ok": True, "obs": self.obs.tolist()}, self.frame()

    def step(self, req):
        import numpy as np

        self.need_env()
        if self.obs is None:
            raise ValueError("step before reset")
        expert_action = None
        if req.get("expert"):
            action = np.asarray(self.policy.get_action(self.obs), dtype=np.float64)
            expert_action = np.clip(action, -1.0, 1.0)
            noise = float(req.get("noise", 0.0))
            if noise > 0:
                action = action + self.rng.normal(0.0, noise, size=action.shape)
        else:
            action = np.asarray(req["action"], dtype=np.float64)
            if action.shape != (4,) or not np.all(np.isfinite(action)):
                raise ValueError(f"an action is 4 finite numbers, got {req['action']!r}")
        action = np.clip(action, -1.0, 1.0)
        self.steps_done += 1
        if self.die_after and self.steps_done >= self.die_after:
            print("fault injection: simulated crash", file=sys.stderr, flush=True)
            if self.linger > 0:
                import time

                os.close(0)
                self.out.close()
                time.sleep(self.linger)
            os._exit(3)
        self.obs, reward, _, truncated, info = self.env.step(action)
        header = {
            "ok": True,
            "action": action.tolist(),
            "reward": float(reward),
            "success": bool(info.get("success", 0.0) > 0.5),
            "truncated": bool(truncated),
            "obs": self.obs.tolist(),
        }
        if expert_action is not None:
            header["expert_action"] = expert_action.tolist()
        return header, self.frame()

    def render_bench(self, req):
        """The render-only cost per frame, for `vpdd bench collect`."""
        import time

        self.need_env()
        n = int(req.get("frames", 100))
        self.frame()
        t = time.perf_counter()
        for _ in range(n):
            self.frame()
        return {"ok": True, "ms_per_frame": (time.perf_counter() - t) * 1000.0 / n}

    def need_env(self):
        if self.env is None:
            raise ValueError("no environment: send make first")

    def close_env(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        if self.env is not None:
            self.env.close()
            self.env = None

    def serve(self, lines):
        for line in lines:
            line = line.strip()
            if not line:
                continue
            try:
                req = json.loads(line)
                if not isinstance(req, dict) or "cmd" not in req:
                    raise ValueError("a request is a JSON object with a `cmd`")
                cmd = req["cmd"]
                if cmd == "close":
                    self.close_env()
                    self.reply({"ok": True})
                    return
                if cmd == "make":
                    self.reply(self.make(req))
                elif cmd == "reset":
                    self.reply(*self.reset(req))
                elif cmd == "step":
                    self.reply(*self.step(req))
                elif cmd == "tasks":
                    self.reply({"ok": True, "tasks": self.tasks()})
                elif cmd == "render_bench":
                    self.reply(self.render_bench(req))
                elif cmd == "hello":
                    self.reply({"ok": True, "protocol": PROTOCOL_VERSION})
                else:
                    raise ValueError(f"unknown cmd `{cmd}`")
            except Exception as e:  # every failure is a reply, never a dead process
                traceback.print_exc(file=sys.stderr)
                self.reply({"ok": False, "error": f"{type(e).__name__}: {e}"})


def main():
    out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    # Libraries that print would corrupt the protocol: send their output to stderr.
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    _probe_gl()
    Server(out).serve(sys.stdin)


if __name__ == "__main__":
    main()
