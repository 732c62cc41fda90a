#!/usr/bin/env python3
"""Measures the live-outcome scorer of a running `phaseshift serve` on this machine.

Registers the hand-written lane site (examples/site-lane.json) if needed, answers N predictions
(examples/predict-lane.json, a new seed each) and reports each one's outcome
(examples/outcome-lane.json), then waits until every outcome is scored while reading the
server's CPU time from /proc/PID/stat. Prints the outcomes scored per second, the mean time per
outcome and the share of one core the server used while only the scorer worked: with
`--live-cpu-share S` it should stay at or under S.

    phaseshift serve --api-keys dev-key --no-grpc --live-cpu-share 0.25 &
    python3 scripts/live_scoring_probe.py --pid $! --key dev-key --n 40
"""

import argparse
import json
import os
import time
import urllib.error
import urllib.request

HERE = os.path.dirname(os.path.abspath(__file__))


def call(url, method="GET", body=None, key=None):
    headers = {"content-type": "application/json"}
    if key:
        headers["authorization"] = f"Bearer {key}"
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


def cpu_seconds(pid):
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("--pid", type=int, required=True, help="the server's process id")
    ap.add_argument("--key", required=True, help="an API key the server accepts")
    ap.add_argument("--n", type=int, default=40, help="predictions and outcomes")
    args = ap.parse_args()
    examples = os.path.join(HERE, "..", "examples")
    load = lambda name: json.load(open(os.path.join(examples, name)))
    site, request, outcome = load("site-lane.json"), load("predict-lane.json"), load("outcome-lane.json")
    status, body = call(f"{args.url}/v1/sites", "POST", site, args.key)
    assert status in (201, 409), (status, body)
    ids = []
    for k in range(args.n):
        status, answer = call(f"{args.url}/v1/predict", "POST", dict(request, seed=1000 + k))
        assert status == 200, answer
        status, body = call(f"{args.url}/v1/predictions/{answer['prediction_id']}/outcome", "POST", outcome, args.key)
        assert status == 202, body
        ids.append(answer["prediction_id"])
    t0, c0 = time.monotonic(), cpu_seconds(args.pid)
    candidates = set()
    for i in ids:  # scored oldest first: one poll at a time keeps the probe's own load small
        while True:
            status, view = call(f"{args.url}/v1/predictions/{i}/outcome")
            if status == 200 and view["state"] in ("scored", "failed"):
                break
            time.sleep(0.5)
        assert view["state"] == "scored", view
        candidates |= {s["checkpoint_id"] for s in view["scores"]}
    wall, cpu = time.monotonic() - t0, cpu_seconds(args.pid) - c0
    print(json.dumps({
        "outcomes": args.n,
        "candidates_scored_per_outcome": sorted(candidates),
        "scoring_wall_s": round(wall, 2),
        "outcomes_per_s": round(args.n / wall, 2),
        "server_cpu_s_while_scoring": round(cpu, 2),
        "server_core_share_while_scoring": round(cpu / wall, 3),
    }, indent=1))


if __name__ == "__main__":
    main()
