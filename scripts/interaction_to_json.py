"""An INTERACTION-style recording (clip CSVs) as one recording in the service's JSON form, clip i
shifted by 1000 i s (for tools that cut windows from it, e.g. api_zero_shot.py).

    python3 scripts/interaction_to_json.py DIR SITE_ID OUT.json
"""
import csv, glob, json, math, os, re, sys
d = sys.argv[1]
classes = {"car": "car", "truck": "truck", "bus": "bus", "motorcycle": "motorcycle", "bicycle": "bicycle", "pedestrian": "pedestrian", "van": "car", "trailer": "truck", "pedestrian/bicycle": "pedestrian"}
tracks = {}
for path in sorted(glob.glob(os.path.join(d, "*_tracks_*.csv"))):
    clip = int(re.search(r"_(\d+)\.csv$", path).group(1))
    for row in csv.DictReader(open(path)):
        cls = classes.get(row["agent_type"].lower())
        if cls is None:
            continue
        key = f"{clip:03d}-{os.path.basename(path).split('_')[0]}-{row['track_id']}"
        vx, vy = float(row["vx"] or "nan"), float(row["vy"] or "nan")
        s = {"t_s": round(int(row["timestamp_ms"]) / 1000 + 1000 * clip, 3), "x_m": float(row["x"]), "y_m": float(row["y"])}
        if row.get("psi_rad") not in (None, ""):
            s["heading_rad"] = float(row["psi_rad"])
        if not math.isnan(vx):
            s["speed_mps"] = math.hypot(vx, vy)
        t = tracks.setdefault(key, {"id": key, "class": cls, "samples": []})
        if t["samples"] and t["samples"][-1]["t_s"] >= s["t_s"]:
            continue  # a repeated timestamp: keep the first
        t["samples"].append(s)
json.dump({"site_id": sys.argv[2], "tracks": [t for t in tracks.values() if len(t["samples"]) >= 2]}, open(sys.argv[3], "w"))
print(len(tracks), "tracks")
