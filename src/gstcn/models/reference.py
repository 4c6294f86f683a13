"""An unoptimised, literal forward pass of GSTCN, with the trained model's weights.

It follows the paper's equations one scene, one time step and one vehicle pair at a time, the way the
graph is built in the reference code of the graph-based peers (a double loop over the nodes of every
frame), and runs the GRUs one vehicle at a time. It exists for two reasons:
  * correctness: the vectorised ``GSTCN.forward`` must give the same outputs (tested);
  * speed: ``gstcn bench infer`` reports every optimised path as a ratio to this one.
"""
from __future__ import annotations

import math

import torch

from .common import to_params
from .gstcn import GSTCN


def _edge_weights(pos, valid, kind: str, min_distance: float) -> list[list[float]]:
    """One time step: A + I as nested lists (double loop, Python floats)."""
    n = pos.shape[0]
    p = pos.tolist()
    ok = valid.tolist()
    a = [[0.0] * n for _ in range(n)]
    for i in range(n):
        if not ok[i]:
            continue
        a[i][i] = 1.0
        for j in range(n):
            if j == i or not ok[j]:
                continue
            d = math.hypot(p[i][0] - p[j][0], p[i][1] - p[j][1])
            if kind == "reciprocal":
                a[i][j] = 1.0 / max(d, min_distance)
            elif kind == "distance":
                a[i][j] = d
            else:
                a[i][j] = 1.0
    return a


def reference_adjacency(pos, valid, kind: str = "reciprocal", min_distance: float = 1.0) -> torch.Tensor:
    """One time step: pos [N, 2], valid [N] -> normalised A_hat [N, N] (double loop, Python floats)."""
    n = pos.shape[0]
    a = _edge_weights(pos, valid, kind, min_distance)
    deg = [sum(row) for row in a]
    for i in range(n):
        for j in range(n):
            if a[i][j] != 0.0:
                a[i][j] /= math.sqrt(deg[i] * deg[j])
    return torch.tensor(a, dtype=pos.dtype)


def reference_front_rear(pos, valid, kind: str = "reciprocal", min_distance: float = 1.0) -> list[torch.Tensor]:
    """One time step, ``graph='front-rear'``: [A_front, A_rear] [N, N], each vehicle and its neighbours
    ahead (lon_j > lon_i) or not ahead, every row divided by its sum (double loop, Python floats)."""
    n = pos.shape[0]
    a = _edge_weights(pos, valid, kind, min_distance)
    lon = pos[:, 0].tolist()
    out = []
    for front in (True, False):
        s = [[a[i][j] if i == j or (lon[j] > lon[i]) == front else 0.0 for j in range(n)] for i in range(n)]
        for row in s:
            total = sum(row)
            row[:] = [w / total if total > 0 else 0.0 for w in row]
        out.append(torch.tensor(s, dtype=pos.dtype))
    return out


def reference_tail(hist, hist_mask, veh_mask, kind: str = "own", min_distance: float = 1.0) -> torch.Tensor:
    """One scene: hist [N, T, 2], hist_mask [N, T], veh_mask [N] -> [N, 3, 2], the points the output layer
    reads: the last three history points, or (``own-or-neighbours``) three points through the last position
    with the base velocity, vehicle by vehicle in Python floats."""
    if kind == "own":
        return hist[:, -3:].clone()
    n = hist.shape[0]
    h, m, real = hist.tolist(), hist_mask.tolist(), veh_mask.tolist()
    vel = [None] * n
    for i in range(n):
        if not (real[i] and m[i][-1]):
            continue
        if m[i][-3]:
            vel[i] = [(h[i][-1][c] - h[i][-3][c]) / 2.0 for c in range(2)]
        elif m[i][-2]:
            vel[i] = [h[i][-1][c] - h[i][-2][c] for c in range(2)]
    out = torch.zeros(n, 3, 2, dtype=hist.dtype)
    for i in range(n):
        v = vel[i]
        if v is None:  # the neighbours' velocities, each weighted by 1 / distance at t0
            num, den = [0.0, 0.0], 0.0
            for j in range(n):
                if vel[j] is None:
                    continue
                w = 1.0 / max(math.hypot(h[i][-1][0] - h[j][-1][0], h[i][-1][1] - h[j][-1][1]), min_distance)
                num = [num[c] + w * vel[j][c] for c in range(2)]
                den += w
            v = [num[c] / den if den > 0 else 0.0 for c in range(2)]
        for k in range(3):
            out[i, k] = torch.tensor([h[i][-1][c] - (2 - k) * v[c] for c in range(2)], dtype=hist.dtype)
    return out


@torch.no_grad()
def reference_forward(model: GSTCN, hist, hist_mask, veh_mask) -> torch.Tensor:
    """Same inputs and outputs as ``GSTCN.forward`` (eval mode: no dropout); the paper's model, so not one
    with maneuvers. A calibrated model's jitter tilt (not the paper's: a calibration after training) is
    applied to the loops' output as the model applies it (``models.common.JitterTilt``)."""
    cfg = model.cfg
    if cfg.use_maneuvers:
        raise ValueError("the reference forward is the paper's GSTCN, which has no maneuver classes")
    B, N, T, _ = hist.shape
    outs = []
    for b in range(B):
        idx = torch.nonzero(veh_mask[b]).flatten()
        h = hist[b, idx]  # [n, T, 2]
        hm = hist_mask[b, idx]
        keep = torch.zeros(1, 1, 1, N, dtype=hist.dtype)
        keep[..., idx] = 1
        x = model.embed(model.features(hist[b:b + 1], hist_mask[b:b + 1])) * keep  # [1, C, T, N]
        if cfg.use_gcn:
            for conv, act in zip(model.gcn, model.gcn_act):
                sides = 2 if cfg.graph == "front-rear" else 1
                y = torch.zeros(1, sides * x.shape[1], *x.shape[2:], dtype=x.dtype)
                for t in range(T):
                    if sides == 2:
                        adj = reference_front_rear(h[:, t], hm[:, t], cfg.adjacency, cfg.min_distance)
                    else:
                        adj = [reference_adjacency(h[:, t], hm[:, t], cfg.adjacency, cfg.min_distance)]
                    for k, a in enumerate(adj):  # V'_t = A_t V_t, vehicles as columns; the sides stacked
                        y[0, k * x.shape[1]:(k + 1) * x.shape[1], t, idx] = x[0, :, t, idx] @ a.T
                x = act(conv(y)) * keep
        x = model.temporal(x.transpose(1, 2), keep)  # the convolutions have no per-vehicle loop to undo
        raw = torch.zeros(1, N, cfg.fut_steps, 5, dtype=hist.dtype)
        for v in range(N):  # one vehicle at a time through the prediction module
            seq = x[0, :, :, v].unsqueeze(0)  # [1, F, C]
            if cfg.use_gru:
                enc, hh = model.encoder(seq)
                seq, _ = model.decoder(enc, hh)
            raw[0, v] = model.head(seq)[0]
        tail = reference_tail(hist[b], hist_mask[b], veh_mask[b], cfg.base_velocity, cfg.min_distance)[None]
        outs.append(to_params(raw, tail, cfg.output, cfg.pos_scale)[0])
    return model.jitter_tilt(torch.stack(outs), hist, hist_mask)
