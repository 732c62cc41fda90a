"""A bench recording directory (tracks.parquet + recording.json, as `phaseshift bench generate`
writes it) cut to its first MINUTES: samples and signal changes with t_s < MINUTES * 60 are kept,
the other files are copied. For registering a long recording as one JSON body (the 64-MiB limit)
with the shared api_zero_shot.py. Needs pyarrow.

    python3 scripts/cut_recording.py SRC_DIR DST_DIR MINUTES
"""
import json, os, shutil, sys
import pyarrow.compute as pc
import pyarrow.parquet as pq

src, dst, minutes = sys.argv[1], sys.argv[2], float(sys.argv[3])
end_s = minutes * 60
os.makedirs(dst, exist_ok=True)
tracks = pq.read_table(os.path.join(src, "tracks.parquet"))
pq.write_table(tracks.filter(pc.less(tracks["t_s"], end_s)), os.path.join(dst, "tracks.parquet"))
with open(os.path.join(src, "recording.json")) as f:
    recording = json.load(f)
for log in recording.get("signals", []):
    log["changes"] = [c for c in log["changes"] if c["t_s"] < end_s]
with open(os.path.join(dst, "recording.json"), "w") as f:
    json.dump(recording, f)
for name in os.listdir(src):
    if name not in ("tracks.parquet", "recording.json") and os.path.isfile(os.path.join(src, name)):
        shutil.copy(os.path.join(src, name), dst)
