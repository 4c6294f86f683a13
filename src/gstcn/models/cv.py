"""Constant-velocity baselines, same interface as GSTCN: the Kalman filter (the paper's CV) and the plain
two-point extrapolation from the last two history points (``LastTwoPointsCV``; stronger than the filter on
real US-101 scenes, and what many papers call CV).

State (x, y, vx, vy), white-acceleration process noise with spectral density ``accel_noise`` (m^2/s^3),
position measurements with standard deviation ``meas_std`` (m). The filter runs over each vehicle's
observed history points (missing points: predict only) and then predicts the future; the predicted
position covariance gives sigma_x, sigma_y and rho, so the baseline has an NLL too.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import torch
from torch import nn

from .common import option, spec_field


@dataclass
class CVConfig:
    fut_steps: int = spec_field("fut_steps")
    dt: float = spec_field("dt")  # s between points, from the scene spec's rate
    accel_noise: float = option(0.5, "CV Kalman filter: white-acceleration noise density (m^2/s^3)")
    meas_std: float = option(0.3, "CV Kalman filter: position measurement noise (m)")

    def to_dict(self) -> dict:
        return asdict(self)


class ConstantVelocityKF(nn.Module):
    """Not trained; ``build_model("cv", spec=...)`` sets its horizon and step from a scene spec."""

    def __init__(self, cfg: CVConfig | None = None, **overrides):
        super().__init__()
        self.cfg = cfg = replace(cfg or CVConfig(), **overrides)
        self.fut_steps, self.dt = cfg.fut_steps, cfg.dt
        dt, accel_noise = cfg.dt, cfg.accel_noise
        self.q, self.r = accel_noise, cfg.meas_std ** 2
        F = torch.eye(4, dtype=torch.float64)
        F[0, 2] = F[1, 3] = dt
        self.register_buffer("F", F)
        q1 = torch.tensor([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]], dtype=torch.float64) * accel_noise
        Q = torch.zeros(4, 4, dtype=torch.float64)
        Q[0::2, 0::2] = q1
        Q[1::2, 1::2] = q1
        self.register_buffer("Q", Q)

    def forward(self, hist: torch.Tensor, hist_mask: torch.Tensor, veh_mask: torch.Tensor) -> torch.Tensor:
        B, N, T, _ = hist.shape
        z = hist.double()
        m = (hist_mask & veh_mask.unsqueeze(-1)).double()
        # the state starts at each vehicle's first observed position, standing still with a large variance:
        # started at the origin, a vehicle seen only at t0 had its unobserved history read as motion from
        # the origin (tens of m/s in the wrong direction for vehicles entering the scene)
        first = torch.argmax(m, dim=-1)  # first observed point (0 where none is)
        x = torch.zeros(B, N, 4, dtype=torch.float64, device=hist.device)
        x[..., :2] = z.gather(2, first[..., None, None].expand(-1, -1, 1, 2))[:, :, 0]
        P = torch.diag(torch.tensor([1e4, 1e4, 1e4, 1e4], dtype=torch.float64, device=hist.device)).expand(B, N, 4, 4)
        P = P.clone()
        H = torch.zeros(2, 4, dtype=torch.float64, device=hist.device)
        H[0, 0] = H[1, 1] = 1
        R = torch.eye(2, dtype=torch.float64, device=hist.device) * self.r
        for t in range(T):
            if t > 0:
                x = x @ self.F.T
                P = self.F @ P @ self.F.T + self.Q
            S = H @ P @ H.T + R
            K = P @ H.T @ torch.linalg.inv(S)
            innov = z[:, :, t] - x[..., :2]
            upd = m[:, :, t, None]
            x = x + upd * (K @ innov.unsqueeze(-1)).squeeze(-1)
            P = torch.where(upd[..., None] > 0, (torch.eye(4, dtype=torch.float64, device=hist.device) - K @ H) @ P, P)
        out = []
        for _ in range(self.fut_steps):
            x = x @ self.F.T
            P = self.F @ P @ self.F.T + self.Q
            c = P[..., :2, :2]
            sx, sy = c[..., 0, 0].sqrt(), c[..., 1, 1].sqrt()
            out.append(torch.stack([x[..., 0], x[..., 1], sx, sy, c[..., 0, 1] / (sx * sy)], -1))
        return torch.stack(out, dim=2).to(hist.dtype)


class LastTwoPointsCV(ConstantVelocityKF):
    """Means: the last position plus the velocity between the last two history points (0.2 s at 5 Hz),
    held for the whole future; where the point before t0 is missing, the Kalman filter's mean. Covariances:
    the Kalman filter's (same process model), so that NLL and coverage are defined."""

    def forward(self, hist: torch.Tensor, hist_mask: torch.Tensor, veh_mask: torch.Tensor) -> torch.Tensor:
        out = super().forward(hist, hist_mask, veh_mask)
        both = (hist_mask[:, :, -1] & hist_mask[:, :, -2] & veh_mask).unsqueeze(-1)  # [B, N, 1]
        v = hist[:, :, -1] - hist[:, :, -2]  # metres per step
        steps = torch.arange(1, self.fut_steps + 1, dtype=hist.dtype, device=hist.device).view(1, 1, -1, 1)
        mu = hist[:, :, -1:, :] + v.unsqueeze(2) * steps
        out = out.clone()
        out[..., :2] = torch.where(both.unsqueeze(-1), mu, out[..., :2])
        return out
