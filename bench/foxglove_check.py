"""Foxglove's own reader on our episodes: records a scripted peg insertion in the default encodings (h264 colour and
tactile, depth as msbot.CompressedDepth) and one in the encodings before 0.2, then reads each with `@mcap/core` and
decodes every message with `protobufjs` from the schemas in the file (bench/js/read_episode.mjs), as the Foxglove app
does. The npm packages (pinned) are installed once into ~/.cache/msbot/foxglove-js (needs npm and the registry).

    .venv/bin/python bench/foxglove_check.py [EPISODE.mcap ...]

Passes when every message of every channel decodes, every video message is one access unit of its format (Annex B
for h264 and h265; imported episodes also hold AV1 and VP9), and the keyframes the JavaScript finds (a parameter set
first; AV1's sequence header) are the ones msbot's reader finds.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector import Dataset, Episode, load_task  # noqa: E402
from collector.format.codecs import VIDEO, is_keyframe  # noqa: E402
from collector.record.scripted import record_scripted  # noqa: E402

PACKAGES = ["@mcap/core@2.2.2", "protobufjs@8.8.1", "@foxglove/wasm-zstd@1.0.1"]
CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "msbot" / "foxglove-js"
SCRIPT = Path(__file__).with_name("js") / "read_episode.mjs"


def node_modules() -> Path:
    mods = CACHE / "node_modules"
    if not all((mods / p.rsplit("@", 1)[0]).exists() for p in PACKAGES):
        if not shutil.which("npm"):
            sys.exit("npm is not installed (apt-get install nodejs npm)")
        CACHE.mkdir(parents=True, exist_ok=True)
        subprocess.run(["npm", "install", "--silent", "--prefix", str(CACHE), *PACKAGES], check=True)
    return mods


def check(path: Path, mods: Path) -> bool:
    out = subprocess.run(["node", str(SCRIPT), str(path)], capture_output=True, text=True,
                         env={**os.environ, "NODE_PATH": str(mods)}, timeout=300)
    if out.returncode:
        print(f"{path.name}: @mcap/core failed: {out.stderr.strip().splitlines()[-1:]}")
        return False
    ok = True
    with Episode(path) as ep:
        encodings = {n: ep.encoding(n) for n in ep.streams}
        videos = [n for n in ep.streams if encodings[n].partition(":")[0] in VIDEO]
        keys = {n: sum(is_keyframe(s.message.data, encodings[n].partition(":")[0]) for s in ep.read(n))
                for n in videos}   # our own reading of each message's headers, to hold the JavaScript's against
    for line in out.stdout.splitlines():
        s = json.loads(line)
        name = s["topic"].lstrip("/")
        good = s["decoded"] == s["messages"] > 0
        if s["schema"] == "foxglove.CompressedVideo":
            good &= s["format"] in VIDEO and s["annexB"] and s["keyframes"] == keys[name] > 0
        ok &= good
        print(f"  {s['topic']:9s} {s['schema']:26s} {encodings.get(name) or '-':22s} {s['decoded']}/{s['messages']} "
              f"decoded" + (f", {s['keyframes']} keyframes" if s["keyframes"] else "") + ("" if good else "  FAILED"))
    return ok


def main():
    mods = node_modules()
    paths = [Path(p) for p in sys.argv[1:]]
    with tempfile.TemporaryDirectory() as tmp:
        if not paths:
            spec = load_task("peg_insertion")
            with Dataset(Path(tmp) / "ds", create=True) as ds:
                for enc in (None, {"rgb": "jpeg", "tactile": "jpeg", "depth": "raw"}):
                    row = record_scripted(ds, spec, spec.resolve_params({}), seed=0, max_seconds=8, encodings=enc)
                    paths.append(ds.path_of(row))
        results = []
        for p in paths:
            print(p.name)
            results.append(check(p, mods))
    print(f"Foxglove's reader: {sum(results)} of {len(results)} files decoded whole "
          f"[target: every message of every file]: {'met' if all(results) else 'NOT met'}")
    sys.exit(0 if all(results) else 1)


if __name__ == "__main__":
    main()
