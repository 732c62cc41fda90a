#!/usr/bin/env python3
"""PyTorch reference of the PhaseShift backbone (src/model/), loading our safetensors checkpoints.

Not part of the service: it exists to check the Rust model (parity) and to race it (bench).
The attention here is the textbook form (every key and value slot projected); the Rust model
folds the projections into the query and the output, which is the same function.

    phaseshift_ref.py forward CHECKPOINT INPUTS.safetensors OUT.safetensors
        teacher-forced mixtures of the dumped batch (scene tensors, indices, relative poses)
    phaseshift_ref.py rollout CHECKPOINT INPUTS.safetensors OUT.safetensors
        rollout over the dumped history with the dumped noise, the scene replayed per scenario
    phaseshift_ref.py bench CHECKPOINT [--runs N]
        JSON: eager rollout latency (1 target, N = 6, 100 steps) p50/p95 and batch-32 wall time
"""

import argparse
import json
import math
import sys
import time

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

LEAKY_SLOPE = 0.01
NORM_EPS = 1e-5
POSE = 4  # Δx, Δy, sin Δψ, cos Δψ
SIGNAL_STATES = 5
SPEED = 6  # index of speed in an agent descriptor (after the class one-hot)


class Linear:
    def __init__(self, w, prefix):
        self.weight = w[prefix + ".weight"]
        self.bias = w.get(prefix + ".bias")

    def __call__(self, x):
        return F.linear(x, self.weight, self.bias)


def leaky(x):
    return F.leaky_relu(x, LEAKY_SLOPE)


class Norm:
    def __init__(self, w, prefix):
        self.weight, self.bias = w[prefix + ".weight"], w[prefix + ".bias"]

    def __call__(self, x):
        return F.layer_norm(x, x.shape[-1:], self.weight, self.bias, NORM_EPS)


class Layer:
    """x ← LN(x + Attn(x, kv)); x ← LN(x + FFN(x)), textbook multi-head attention."""

    def __init__(self, w, prefix, heads):
        a = prefix + ".attention."
        self.q, self.k, self.v, self.o = (Linear(w, a + n) for n in "qkvo")
        self.norm1, self.norm2 = Norm(w, prefix + ".norm1"), Norm(w, prefix + ".norm2")
        self.ffn = (Linear(w, prefix + ".ffn_in"), Linear(w, prefix + ".ffn_out")) if prefix + ".ffn_in.weight" in w else None
        self.heads = heads

    def attention(self, x, kv, bias):
        m, s, d = kv.shape
        h, dh = self.heads, d // self.heads
        q = self.q(x).view(m, h, 1, dh)
        k = self.k(kv).view(m, s, h, dh).transpose(1, 2)
        v = self.v(kv).view(m, s, h, dh).transpose(1, 2)
        scores = q @ k.transpose(-1, -2) / math.sqrt(dh) + bias.view(m, 1, 1, s)
        out = (torch.softmax(scores, -1) @ v).reshape(m, d)
        return self.o(out)

    def __call__(self, x, kv, bias):
        x = self.norm1(x + self.attention(x, kv, bias))
        if self.ffn is None:
            return x
        fin, fout = self.ffn
        return self.norm2(x + fout(leaky(fin(x))))


class PhaseShift:
    def __init__(self, weights, config):
        w = weights
        self.cfg = config
        t = lambda n: Linear(w, "spatial." + n)
        self.agent, self.lane, self.stop, self.signal = t("phi_agent"), t("phi_lane"), t("phi_stop"), t("phi_sig")
        self.pose_neighbor, self.pose_pedestrian = t("pose_neighbor"), t("pose_pedestrian")
        self.pose_lane, self.pose_stop = t("pose_lane"), t("pose_stop")
        self.spatial = [Layer(w, f"spatial.layer{i}", config["spatial_heads"]) for i in range(config["spatial_layers"])]
        self.temporal = [Layer(w, f"temporal.layer{i}", config["temporal_heads"]) for i in range(config["temporal_layers"])]
        self.rpe_in, self.rpe_out = Linear(w, "temporal.rpe_in"), Linear(w, "temporal.rpe_out")
        self.logits, self.params = Linear(w, "head.logits"), Linear(w, "head.params")

    def encode(self, ego, neighbors, pedestrians, lanes, stop_lines, key_bias):
        """Spatial encoder: (M, d) ego embeddings of M scene-steps."""
        actor = lambda x, pose: leaky(self.agent(x[..., POSE:])) + leaky(pose(x[..., :POSE]))
        e = leaky(self.agent(ego))
        lane = leaky(self.lane(lanes[..., POSE:])) + leaky(self.pose_lane(lanes[..., :POSE]))
        desc = stop_lines.shape[-1] - POSE - SIGNAL_STATES
        stop = (
            leaky(self.stop(stop_lines[..., POSE : POSE + desc]))
            + leaky(self.pose_stop(stop_lines[..., :POSE]))
            + leaky(self.signal(stop_lines[..., POSE + desc :]))
        )
        kv = torch.cat([e[:, None], actor(neighbors, self.pose_neighbor), actor(pedestrians, self.pose_pedestrian), lane, stop], 1)
        x = e
        for layer in self.spatial:
            x = layer(x, kv, key_bias)
        return x

    def decode(self, query, history, relative, bias):
        """Temporal decoder and GMM head: (logits (Q, K), mu (Q, K, 2), log_sigma (Q, K, 2))."""
        kv = history + self.rpe_out(leaky(self.rpe_in(relative)))
        x = query
        for layer in self.temporal:
            x = layer(x, kv, bias)
        k = self.cfg["mixtures"]
        p = self.params(x).view(-1, k, 4)
        lo, hi = self.cfg["log_sigma_range"]
        return self.logits(x), p[..., :2], p[..., 2:].clamp(lo, hi)


def load(checkpoint):
    meta = json.load(open(checkpoint + ".json"))
    return PhaseShift(load_file(checkpoint + ".safetensors"), meta["config"])


SCENE = ("ego", "neighbors", "pedestrians", "lanes", "stop_lines", "key_bias")


def forward(model, inputs):
    e = model.encode(*(inputs[n] for n in SCENE))
    bq, w = inputs["bias"].shape
    query = e[inputs["query_index"].long()]
    history = e[inputs["key_index"].long()].view(bq, w, -1)
    logits, mu, log_sigma = model.decode(query, history, inputs["relative"], inputs["bias"])
    return {"logits": logits, "mu": mu, "log_sigma": log_sigma}


def relative(query, keys, cfg):
    """(R, W, 5) poses of `keys` (R, W, 3: x, y, heading, newest first) relative to `query` (R, 3)."""
    dx, dy = keys[..., 0] - query[:, None, 0], keys[..., 1] - query[:, None, 1]
    c, s = torch.cos(query[:, 2])[:, None], torch.sin(query[:, 2])[:, None]
    scale = cfg["rpe_position_scale_m"]
    dpsi = keys[..., 2] - query[:, None, 2]
    w = keys.shape[1]
    dt = -torch.arange(w, dtype=torch.float64) * cfg["dt_s"]
    return torch.stack([(c * dx + s * dy) / scale, (-s * dx + c * dy) / scale, torch.sin(dpsi), torch.cos(dpsi), dt.expand_as(dx)], -1).float()


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


@torch.no_grad()
def rollout(model, history_scene, poses, replay, samples, horizon, noise=None, speed_scale=20.0, chord_steps=5, min_heading_chord=1.0):
    """Rollout of every scenario `samples` times: `history_scene` per-field (S·W, …) scene
    tensors of the W observed steps of S scenarios (oldest first), `poses` (S, W, 3) float64,
    `replay` per-field (S, …) the scene replayed at every generated step (ego overwritten),
    `noise` (H, S·N, 3) uniforms and standard normals (drawn here when None). A generated
    pose's heading comes from the chord from the pose k = `chord_steps` back (kept below
    `min_heading_chord` metres), its speed from the same chord (the causal rule of
    src/data/kinematics.rs). Returns (S·N, H, 3) poses."""
    cfg = model.cfg
    s_count, w = poses.shape[:2]
    rows = s_count * samples
    e = model.encode(*(history_scene[n] for n in SCENE)).view(s_count, w, -1)
    history = e.flip(1).repeat_interleave(samples, 0)  # newest first
    pose = poses.flip(1).repeat_interleave(samples, 0).clone()
    ego = history_scene["ego"].view(s_count, w, -1)[:, -1].repeat_interleave(samples, 0).clone()
    bias = torch.zeros(rows, w)
    scene = {n: replay[n].repeat_interleave(samples, 0) for n in SCENE}
    out = torch.empty(rows, horizon, 3, dtype=torch.float64)
    if noise is None:
        noise = torch.cat([torch.rand(horizon, rows, 1, dtype=torch.float64), torch.randn(horizon, rows, 2, dtype=torch.float64)], -1)
    for k in range(horizon):
        logits, mu, log_sigma = model.decode(history[:, 0], history, relative(pose[:, 0], pose, cfg), bias)
        pi = torch.softmax(logits.double(), -1)
        j = torch.searchsorted(pi.cumsum(-1), noise[k, :, :1].contiguous(), right=True).clamp(max=pi.shape[1] - 1)[:, 0]
        idx = torch.arange(rows)
        disp = mu[idx, j].double() + log_sigma[idx, j].double().exp() * noise[k, :, 1:]
        prev = pose[:, 0]
        c, s = torch.cos(prev[:, 2]), torch.sin(prev[:, 2])
        xy = torch.stack([prev[:, 0] + c * disp[:, 0] - s * disp[:, 1], prev[:, 1] + s * disp[:, 0] + c * disp[:, 1]], -1)
        back = min(chord_steps, pose.shape[1])
        chord = xy - pose[:, back - 1, :2]
        length = torch.hypot(chord[:, 0], chord[:, 1])
        heading = torch.where(length >= min_heading_chord, torch.atan2(chord[:, 1], chord[:, 0]), prev[:, 2])
        nxt = torch.cat([xy, heading[:, None]], -1)
        out[:, k] = nxt
        speed = length / (back * cfg["dt_s"])
        ego[:, SPEED] = (speed / speed_scale).float()
        ego[:, SPEED + 1] = (wrap(heading - prev[:, 2]) / cfg["dt_s"]).float()
        ego[:, SPEED + 2 :] = 1.0
        pose = torch.cat([nxt[:, None], pose[:, :-1]], 1)
        if k + 1 == horizon:
            break
        scene["ego"] = ego
        e_new = model.encode(*(scene[n] for n in SCENE))
        history = torch.cat([e_new[:, None], history[:, :-1]], 1)
    return out


def synthetic(model, targets, steps, seed):
    """Scenes with every slot present and poses driving straight, as in `bench perf`."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *shape: torch.rand(*shape, generator=g) * 2 - 1
    m = targets * steps
    agent = 6 + 4
    scene = {
        "ego": r(m, agent),
        "neighbors": r(m, 10, POSE + agent),
        "pedestrians": r(m, 4, POSE + agent),
        "lanes": r(m, 30, POSE + 1 + 4),
        "stop_lines": r(m, 4, POSE + 1 + SIGNAL_STATES),
        "key_bias": torch.zeros(m, 49),
    }
    poses = torch.stack([torch.arange(steps, dtype=torch.float64), torch.zeros(steps, dtype=torch.float64), torch.zeros(steps, dtype=torch.float64)], -1)
    replay = {n: t.view(targets, steps, *t.shape[1:])[:, -1] for n, t in scene.items()}
    return scene, poses.expand(targets, steps, 3), replay


def bench(model, runs):
    w = model.cfg["history_steps"]
    figures = {"torch_version": torch.__version__, "threads": torch.get_num_threads()}
    for targets, reps in ((1, runs), (32, 1)):
        scene, poses, replay = synthetic(model, targets, w, 0)
        rollout(model, scene, poses, replay, 6, 2)
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            rollout(model, scene, poses, replay, 6, 100)
            times.append(time.perf_counter() - t0)
        times.sort()
        if targets == 1:
            figures["rollout_batch1_p50_ms"] = 1e3 * times[(len(times) - 1) // 2]
            figures["rollout_batch1_p95_ms"] = 1e3 * times[max(0, math.ceil(0.95 * len(times)) - 1)]
        else:
            figures["rollout_batch32_ms"] = 1e3 * times[0]
    return figures


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("command", choices=["forward", "rollout", "bench"])
    ap.add_argument("checkpoint", help="checkpoint base path (without .safetensors/.json)")
    ap.add_argument("inputs", nargs="?")
    ap.add_argument("out", nargs="?")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1, help="intra-op threads (1 was fastest on the shared 2-core machine)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load(args.checkpoint)
    if args.command == "bench":
        print(json.dumps(bench(model, args.runs)))
        return
    inputs = load_file(args.inputs)
    if args.command == "forward":
        save_file({k: v.contiguous() for k, v in forward(model, inputs).items()}, args.out)
    else:
        split = lambda prefix: {n: inputs[prefix + n] for n in SCENE}
        samples, horizon = int(inputs["samples"].item()), inputs["noise"].shape[0]
        out = rollout(model, split("history."), inputs["poses"], split("replay."), samples, horizon, inputs["noise"])
        save_file({"trajectories": out.contiguous()}, args.out)


if __name__ == "__main__":
    sys.exit(main())
