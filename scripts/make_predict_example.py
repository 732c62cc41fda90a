"""Writes examples/predict.json: a ready /v1/predict request against the shipped site s7, cut
from the test interval of a benchmark recording (`phaseshift bench generate --out data/bench`).

Usage: python3 scripts/make_predict_example.py data/bench/s7 examples/predict.json
Needs pyarrow (pip install pyarrow); the service itself does not.
"""
import json
import sys
from collections import defaultdict

import pyarrow.parquet as pq

site_dir, out = sys.argv[1], sys.argv[2]
rows = pq.read_table(f"{site_dir}/tracks.parquet").to_pylist()
meta = json.load(open(f"{site_dir}/recording.json"))
tracks = defaultdict(list)
for r in rows:
    tracks[(r["track_id"], r["class"])].append(r)
t_end = max(r["t_s"] for r in rows)
t0 = 0.95 * t_end  # inside the test interval (the last 8.5 % of the recording)


def sample(r):
    s = {"t_s": round(r["t_s"], 3), "x_m": round(r["x_m"], 3), "y_m": round(r["y_m"], 3)}
    for k in ("heading_rad", "speed_mps"):
        if r[k] is not None:
            s[k] = round(r[k], 4)
    return s


# The first moving car whose history of 20 consecutive samples ends after t0.
ego = None
for (tid, cls), samples in sorted(tracks.items(), key=lambda kv: kv[1][0]["t_s"]):
    if cls != "car" or samples[0]["t_s"] < t0 or len(samples) < 40:
        continue
    history = samples[:20]
    steps = [round(s["t_s"] * 10) for s in history]
    if steps == list(range(steps[0], steps[0] + 20)) and (history[-1]["speed_mps"] or 0) > 3.0:
        ego = (tid, cls, history)
        break
assert ego, "no suitable ego"
tid, cls, history = ego
start, now = history[0]["t_s"], history[-1]["t_s"]
horizon_steps = 50
until = now + horizon_steps * 0.1 + 1e-6
context = []
for (other, ocls), samples in tracks.items():
    if other == tid:
        continue
    window = [sample(s) for s in samples if start - 1e-6 <= s["t_s"] <= until]
    if window:
        context.append({"id": other, "class": ocls, "samples": window})
signals = []
for log in meta["signals"]:
    before = [c for c in log["changes"] if c["t_s"] <= start]
    during = [c for c in log["changes"] if start < c["t_s"] <= until]
    changes = ([{"t_s": start, "raw_state": before[-1]["raw_state"]}] if before else []) + during
    signals.append({"group_id": log["group_id"], "changes": changes})
request = {
    "site_id": meta["site_id"],
    "horizon_steps": horizon_steps,
    "samples": 6,
    "seed": 7,
    "targets": [{"id": tid, "class": cls, "history": [sample(s) for s in history]}],
    "context": {"tracks": context, "signals": signals},
}
json.dump(request, open(out, "w"), indent=1)
print(f"{out}: ego {tid} at t = {now:.1f} s, {len(context)} context tracks")
