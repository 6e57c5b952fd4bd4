"""A joint-space LeRobot dataset written by lerobot itself (LeRobotDataset.create / add_frame / save_episode, the
calls lerobot-record makes), for the import benchmark and for test samples. Runs inside a lerobot venv: lerobot
0.4 and newer write v3.0 (`--vcodec` chooses the encoder), 0.3 writes v2.1 (its own encoder, SVT-AV1):

    ~/.cache/msbot/lerobot-venv/bin/python bench/lerobot_write.py OUT --episodes 20 --seconds 15 \
        [--size 640x480] [--cameras front,wrist] [--vcodec libsvtav1|h264|hevc] [--fps 30] [--seed 0]

An SO-101-like arm: six joint positions in degrees (the last the gripper, 0-100), action = the next state, a
reach / grasp / transport / release motion with noise; cameras see moving textured shapes, so the encoder has
edges and motion to code (flat frames would make the video unrealistically small).
"""
import argparse
import sys

import numpy as np

TASK = "Pick up the cube and put it in the box"
JOINTS = ["shoulder_pan.pos", "shoulder_lift.pos", "elbow_flex.pos", "wrist_flex.pos", "wrist_roll.pos",
          "gripper.pos"]


def trajectory(n: int, rng) -> np.ndarray:
    """(n, 6) joint positions: four phases with smooth moves, the gripper closing in the second, opening in the
    fourth."""
    cuts = np.sort(rng.uniform(0.15, 0.85, 3)) * n
    t = np.arange(n)
    phase = np.searchsorted(cuts, t, side="right")
    targets = rng.uniform(-60, 60, (4, 5))
    q = np.zeros((n, 6))
    for j in range(5):
        q[:, j] = np.interp(t, [0, *cuts, n], [0, *targets[:, j]])
    q[:, 5] = np.where((phase == 1) | (phase == 2), 10.0, 80.0)
    return q + rng.normal(0, 0.3, q.shape)


def frame(k: int, h: int, w: int, base: np.ndarray) -> np.ndarray:
    img = base.copy()
    x, y = (k * 7) % (w - 60), (k * 3) % (h - 60)
    img[y:y + 60, x:x + 60] = (200, 60 + k % 100, 40)
    return img


def main():
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seconds", type=float, default=15.0)
    p.add_argument("--fps", type=int, default=30)
    p.add_argument("--size", default="640x480")
    p.add_argument("--cameras", default="front,wrist")
    p.add_argument("--vcodec", default="libsvtav1")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    import inspect

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    new_api = "rgb_encoder" in inspect.signature(LeRobotDataset.create).parameters
    w, h = (int(v) for v in args.size.split("x"))
    cams = [c for c in args.cameras.split(",") if c]
    features = {"action": {"dtype": "float32", "shape": (6,), "names": JOINTS},
                "observation.state": {"dtype": "float32", "shape": (6,), "names": JOINTS}}
    for c in cams:
        features[f"observation.images.{c}"] = {"dtype": "video", "shape": (h, w, 3),
                                               "names": ["height", "width", "channels"]}
    extra = {}
    if new_api:
        from lerobot.configs.video import RGBEncoderConfig
        extra["rgb_encoder"] = RGBEncoderConfig(vcodec=args.vcodec)
    ds = LeRobotDataset.create("local/msbot-bench", fps=args.fps, features=features, root=args.out,
                               robot_type="so101_follower", use_videos=True, **extra)
    rng = np.random.default_rng(args.seed)
    yy, xx = np.mgrid[0:h, 0:w]
    bases = {c: np.clip(np.stack([xx * 255 // w, yy * 255 // h, (xx + yy + 40 * i) % 256], -1)
                        + rng.integers(-8, 9, (h, w, 3)), 0, 255).astype(np.uint8) for i, c in enumerate(cams)}
    n = int(round(args.seconds * args.fps))
    for e in range(args.episodes):
        q = trajectory(n + 1, rng)
        for k in range(n):
            item = {"action": q[k + 1].astype(np.float32), "observation.state": q[k].astype(np.float32)}
            for i, c in enumerate(cams):
                item[f"observation.images.{c}"] = frame(k + 13 * i + e, h, w, bases[c])
            if new_api:
                ds.add_frame({**item, "task": TASK})
            else:
                ds.add_frame(item, task=TASK)
        ds.save_episode()
        print(f"episode {e + 1}/{args.episodes}", file=sys.stderr, flush=True)
    if hasattr(ds, "finalize"):
        ds.finalize()


if __name__ == "__main__":
    main()
