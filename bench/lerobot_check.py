"""Our LeRobot exports loaded by the real, newest lerobot: every frame of every stream, depth, labels, the visualiser.

    .venv/bin/python bench/lerobot_check.py [--episodes 2] [--tasks pouring,peg_insertion,arm]
                                            [--venv ~/.cache/msbot/lerobot-venv]

lerobot needs Python >= 3.12 and its own torch, so it lives in a venv of its own (`lerobot[dataset,viz]`, the
newest release), made once and cached (about 7 GB,
a CUDA torch from PyPI; minutes to install). The script records a pouring and a peg-insertion dataset in the
simulator, rule-labels them, exports each at 5 and 30 fps, and in the lerobot venv checks with `LeRobotDataset`:
every frame of every video decodes within lerobot's timestamp tolerance (1e-4 s); depth comes back as the exact
millimetres (compared with PyAV's lossless decode of the same file, which the test suite compares with the source
episodes); `observation.stage` and the subtask rows match the catalog's labels; `lerobot-dataset-viz --save 1`
writes an .rrd file (of the same export without the language column: lerobot 0.7.1's visualiser batches with torch's
default collate, which fails on the language column lerobot itself declares, whoever wrote it). CI does not run it
(the install is large); tests/export keeps fast checks of the same facts.

`arm` is a robot of another shape: a joint-space arm (tests/data/specs/so101_pick.toml: a 6-element action vector
and state, cameras `front` and `wrist`, plus a depth camera `gripper_depth` and a 3-element `wrench` sensor),
synthetic episodes (collector.record.synthetic.make_episode) with labels that change stage at uneven steps, exported
at its control rate (30 Hz: one frame per step) and at 15 fps. There lerobot must also give the features' shapes and
element names as the spec has them, and every frame's action, state and wrench as the source episode holds them.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from collector import Dataset, load_task, parse_task  # noqa: E402
from collector.cli import main as msbot  # noqa: E402
from collector.progress import track  # noqa: E402
from collector.record.scripted import record_scripted  # noqa: E402
from collector.record.synthetic import make_episode  # noqa: E402

# Runs inside the lerobot venv: argv = export dir, expected.json; prints one JSON line of findings.
CHECK = r'''
import json, sys
import av, numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root, expected = sys.argv[1], json.load(open(sys.argv[2]))
ds = LeRobotDataset("local/msbot-check", root=root)   # default tolerance_s = 1e-4
keys = ds.meta.video_keys
out = {"frames": len(ds), "video_keys": keys, "decoded": {k: 0 for k in keys}, "depth_exact": None,
       "stage_ok": True, "subtasks_ok": True, "lerobot": __import__("lerobot").__version__,
       "features_ok": None, "vectors_ok": None}
vectors = expected.get("vectors", {})   # feature -> {"shape", "names", "rows": {episode: [[...], ...]}}
if vectors:
    out["features_ok"] = all(list(ds.meta.features[k]["shape"]) == v["shape"] and ds.meta.features[k]["names"] ==
                             v["names"] for k, v in vectors.items())
    out["vectors_ok"] = True
depth_key = next((k for k in keys if k.endswith("depth")), None)
ref = {}
if depth_key:   # PyAV's lossless decode of the same file: the millimetres the export wrote
    for f in sorted(__import__("glob").glob(f"{root}/videos/{depth_key}/*/*.mp4")):
        with av.open(f) as c:
            s = c.streams.video[0]
            ref[f] = [fr.to_ndarray(format="gray12le") for fr in c.decode(s)]
    flat = [a for f in sorted(ref) for a in ref[f]]
    out["depth_exact"] = True
for i in range(len(ds)):
    item = ds[i]
    for k in keys:
        assert item[k].numel() > 0
        out["decoded"][k] += 1
    e = int(item["episode_index"]); fi = int(item["frame_index"])
    if int(item["observation.stage"]) != expected["stages"][str(e)][fi]:
        out["stage_ok"] = False
    for k, v in vectors.items():
        got = item[k].numpy()
        if list(got.shape) != v["shape"] or not np.allclose(got, v["rows"][str(e)][fi], atol=1e-5):
            out["vectors_ok"] = False
    if depth_key:
        got = item[depth_key].numpy().reshape(flat[i].shape)
        if not np.array_equal(np.rint(got).astype(np.int64), flat[i].astype(np.int64)):
            out["depth_exact"] = False
            out.setdefault("depth_max_error_mm", 0)
            out["depth_max_error_mm"] = max(out["depth_max_error_mm"], int(np.abs(np.rint(got) - flat[i]).max()))
lang = ds.hf_dataset.with_format(None)
for e, names in expected["subtasks"].items():
    rows = next(r["language_persistent"] for r in lang if int(r["episode_index"]) == int(e))
    if [r["content"] for r in rows if r["style"] == "subtask"] != names:
        out["subtasks_ok"] = False
print(json.dumps(out))
'''


def lerobot_venv(path: Path) -> Path:
    py = path / "bin" / "python"
    if py.exists() and subprocess.run([str(py), "-c", "import lerobot, rerun"], capture_output=True).returncode == 0:
        return py
    candidates = [shutil.which("python3.12"),
                  *sorted(glob.glob(os.path.expanduser("~/.pyenv/versions/3.12*/bin/python3.12")))]
    base = next((c for c in candidates if c), None)
    if base is None:
        raise SystemExit("lerobot needs Python >= 3.12; no python3.12 found (PATH or ~/.pyenv)")
    print(f"making the lerobot venv in {path} (once; ~7 GB, several minutes)", flush=True)
    if not py.exists():
        subprocess.run([base, "-m", "venv", str(path)], check=True)
    subprocess.run([str(py), "-m", "pip", "install", "-q", "lerobot[dataset,viz]"], check=True)
    return py


def record(root: Path, task: str, n: int) -> Path:
    spec = load_task(task)
    with Dataset(root, create=True) as ds:
        for k in track(range(n), f"recording {task}"):
            record_scripted(ds, spec, spec.resolve_params({}), seed=100 + k)
    assert msbot(["label", "rules", str(root)]) == 0
    return root


ARM = ROOT / "tests" / "data" / "specs" / "so101_pick.toml"


def arm_spec():
    text = ARM.read_text().replace('modalities = ["front", "wrist"]',
                                   'modalities = ["front", "wrist", "gripper_depth", "wrench"]')
    text += ('\n[sensors.gripper_depth]\nkind = "depth"\n\n[sensors.wrench]\nkind = "vector"\n'
             'names = ["fx", "fy", "fz"]\nunits = "N"\n')
    return parse_task(text, str(ARM))


def record_arm(root: Path, n: int) -> Path:
    """Synthetic joint-space episodes (a random walk of the joints, the state lagging the action), labelled with
    stages of uneven length as a human revision."""
    spec = arm_spec()
    rng = np.random.default_rng(0)
    with Dataset(root, create=True) as ds:
        for k in track(range(n), "writing arm episodes"):
            steps = 90 + 7 * k
            actions = np.cumsum(rng.normal(0, 1.5, (steps, 6)), axis=0)
            cuts = np.sort(rng.choice(np.arange(5, steps - 5), 3, replace=False))
            labels = np.searchsorted(cuts, np.arange(steps), side="right").tolist()
            row = make_episode(ds, spec, actions, states=np.vstack([actions[:1], actions[:-1]]), seed=k,
                               size=(64, 48), episode_id=f"arm-{k:02d}",
                               encodings={"front": "h264", "wrist": "jpeg", "gripper_depth": "delta"})
            ds.catalog.add_revision(row.id, labels, "human", "bench")
    return root


DATA = ROOT / "tests" / "data"
IMPORTED = {   # the public samples of tests/data, as `--tasks imported` brings them in: (command, source, --fps)
    "lerobot-so101-real": ("lerobot", DATA / "lerobot-v30-so101-nimicurtis-ros2conv", None),
    "lerobot-v21": ("lerobot", DATA / "lerobot-v21-lerobot-0.3.3-so101", None),
    "rosbag2-mcap": ("rosbag", DATA / "mcap-ros2-kalanos-tiny-synthetic" / "mcap_tiny.mcap", None),
    "rosbag1-fetch": ("rosbag", DATA / "rosbag1-fetch-calibration-jointstate" / "calibration_poses.bag", 1),
    "rosbag2-db3": ("rosbag", DATA / "rosbag2-deepen-grade-synthetic-db3", None),
    "msbot-code-pour": ("msbot-code", DATA / "msbot-code" / "data" / "pour", None),
    "msbot-code-peg": ("msbot-code", DATA / "msbot-code" / "data" / "peg", None),
}


def record_imported(root: Path, name: str) -> Path:
    """Other people's data: imported with its starting spec or map, labelled by change points."""
    command, src, _ = IMPORTED[name]
    assert msbot(["import", command, str(src), str(root)]) == 0
    assert msbot(["label", "changepoint", str(root)]) == 0
    return root


def expected_vectors(root: Path, out: Path) -> dict:
    """The arm's action, state and wrench per exported frame (the export's own frame-to-step mapping is what
    tests/export checks against the source; here lerobot must give back what the parquet holds)."""
    import pyarrow.parquet as pq
    spec = arm_spec()
    t = pq.read_table(sorted((out / "data").rglob("*.parquet"))[0]).to_pydict()
    got = {}
    for key, names in (("action", spec.action_vector.names), ("observation.state", spec.state.names),
                       ("observation.wrench", spec.sensors["wrench"].vector.names)):
        rows: dict[str, list] = {}
        for e, v in zip(t["episode_index"], t[key]):
            rows.setdefault(str(e), []).append(v)
        got[key] = {"shape": [len(names)], "names": list(names), "rows": rows}
    with Dataset(root) as ds:   # at the control rate the action is the source's, step for step
        for e, row in enumerate(ds.catalog.episodes()):
            with ds.open(row.id) as ep:
                src = ep.action_values().astype(np.float32)
            if len(src) == len(got["action"]["rows"][str(e)]) and \
                    not np.array_equal(np.array(got["action"]["rows"][str(e)], np.float32), src):
                raise SystemExit(f"arm episode {e}: exported actions differ from the source")
    return got


def expected_labels(root: Path) -> dict:
    with Dataset(root) as ds:
        rows = ds.catalog.episodes()
        with ds.open(rows[0].id) as ep:
            spec = ep.spec
        stages, subtasks = {}, {}
        for e, row in enumerate(rows):
            labels = ds.catalog.current(row.id).labels
            stages[str(e)] = labels
            subtasks[str(e)] = [spec.stages[s] for k, s in enumerate(labels) if k == 0 or s != labels[k - 1]]
    return {"stages": stages, "subtasks": subtasks}


def load_task_rate(root: Path) -> float:
    with Dataset(root) as ds, ds.open(ds.catalog.episodes()[0].id) as ep:
        return ep.spec.control_hz


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--tasks", default="pouring,peg_insertion,arm,imported",
                    help="comma-separated: pouring, peg_insertion (simulated), arm (a synthetic joint-space robot), "
                         "imported (each public sample of tests/data, imported and labelled by change points), or "
                         "one of the samples by name")
    ap.add_argument("--venv", type=Path, default=Path.home() / ".cache" / "msbot" / "lerobot-venv")
    args = ap.parse_args()
    py = lerobot_venv(args.venv)
    version = subprocess.run([str(py), "-c", "import lerobot; print(lerobot.__version__)"], capture_output=True,
                             text=True).stdout.strip()
    viz = py.with_name("lerobot-dataset-viz")
    failures = viz_failures = runs = 0
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    tasks = [x for t in tasks for x in (IMPORTED if t == "imported" else [t])]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        check = tmp / "check.py"
        check.write_text(CHECK)
        for task in tasks:
            if task in IMPORTED:
                src = record_imported(tmp / task, task)
                rates = (IMPORTED[task][2] or int(round(load_task_rate(src))),)
            else:
                src = record_arm(tmp / task, args.episodes) if task == "arm" else record(tmp / task, task,
                                                                                          args.episodes)
                rates = (30, 15) if task == "arm" else (5, 30)
            for fps in rates:
                runs += 1
                out = tmp / f"{task}-{fps}"
                assert msbot(["export", "lerobot", str(src), str(out), "--fps", str(fps), "--split", "1/0"]) == 0
                if fps != load_task_rate(src):   # off the control rate each step's labels hold over its frames
                    exp = {"stages": {}, "subtasks": expected_labels(src)["subtasks"]}
                    import pyarrow.parquet as pq
                    t = pq.read_table(sorted((out / "data").rglob("*.parquet"))[0]).to_pydict()
                    for e, s in zip(t["episode_index"], t["observation.stage"]):
                        exp["stages"].setdefault(str(e), []).append(s)
                else:
                    exp = expected_labels(src)
                if task == "arm":
                    exp["vectors"] = expected_vectors(src, out)
                (tmp / "expected.json").write_text(json.dumps(exp))
                t0 = time.perf_counter()
                r = subprocess.run([str(py), str(check), str(out), str(tmp / "expected.json")], capture_output=True,
                                   text=True)
                took = time.perf_counter() - t0
                if r.returncode != 0:
                    failures += 1
                    print(f"{task} @ {fps} fps: LeRobotDataset FAILED: {r.stderr.strip().splitlines()[-1]}")
                    continue
                res = json.loads(r.stdout.strip().splitlines()[-1])
                # lerobot-dataset-viz batches frames with torch's default collate, which cannot batch the language
                # column lerobot itself declares (its None fields; lerobot's own lerobot_collate_fn can, the viewer
                # does not use it), so the viewer is shown the same export without that column
                plain = tmp / f"{task}-{fps}-no-language"
                assert msbot(["export", "lerobot", str(src), str(plain), "--fps", str(fps), "--split", "1/0",
                              "--no-language"]) == 0
                v = subprocess.run([str(viz), "--repo-id", "local/msbot-check", "--root", str(plain),
                                    "--episode-index", "0", "--save", "1", "--output-dir", str(tmp / "viz")],
                                   capture_output=True, text=True)
                rrds = list((tmp / "viz").glob("*.rrd")) if v.returncode == 0 else []
                decoded = ", ".join(f"{k.rsplit('.', 1)[-1]} {n}" for k, n in res["decoded"].items())
                ok = (res["depth_exact"] in (True, None) and res["stage_ok"] and res["subtasks_ok"]
                      and res["features_ok"] in (True, None) and res["vectors_ok"] in (True, None)
                      and all(n == res["frames"] for n in res["decoded"].values()))
                failures += not ok
                viz_failures += not rrds
                ok = ok and rrds
                print(f"{task} @ {fps} fps: {'ok' if ok else 'FAILED'} - lerobot {res['lerobot']} loaded "
                      f"{res['frames']} frames; decoded {decoded} "
                      f"(tolerance 1e-4 s); depth exact mm: {res['depth_exact']}; stages match: {res['stage_ok']}; "
                      f"subtask rows match: {res['subtasks_ok']}; "
                      + (f"vector shapes and names: {res['features_ok']}, values: {res['vectors_ok']}; "
                         if res["features_ok"] is not None else "")
                      + "lerobot-dataset-viz --save 1 (no language column): "
                      f"{rrds[0].name if rrds else 'FAILED ' + (v.stderr.strip().splitlines() or ['?'])[-1]} "
                      f"({took:.0f} s)")
                shutil.rmtree(tmp / "viz", ignore_errors=True)
    print(f"lerobot {version}: LeRobotDataset loads {runs - failures} of {runs} exports as exported; "
          f"lerobot-dataset-viz draws {runs - viz_failures} of {runs} [target: {runs} of {runs} both]")
    sys.exit(1 if failures or viz_failures else 0)


if __name__ == "__main__":
    main()
