"""Trained baselines of the paper's tables, with GSTCN's predictor interface (``models/common.py``).

* V-LSTM (the paper's [Zhao et al. 2019] vanilla LSTM): an LSTM encoder-decoder on the target's own past,
  no neighbours.
* CS-LSTM (Deo & Trivedi 2018, "Convolutional social pooling"): per-vehicle LSTM encoder; the encodings of
  the neighbours are placed on a 13 x 3 grid around the target (13 cells of 15 ft = 4.572 m along the road,
  3 lanes of 3.66 m: the target's and the two adjacent ones), convolved (3x3 64->64, 3x1 64->16, max-pool
  2x1) into an 80-d social context, concatenated with the target's own 32-d dynamics and decoded by an
  LSTM (128) into bivariate Gaussians.
* CS-LSTM-M: the same with maneuvers, as in its paper: 3 lateral classes (keep lane, left, right) and 2
  longitudinal ones (normal, braking) are predicted from the context by softmax heads, and the decoder is
  conditioned on the one-hot maneuvers. Training uses the true maneuvers (labels from the ground-truth
  future, :func:`maneuver_labels`) plus the cross-entropy of both heads; ``forward`` returns the trajectory
  of the most probable maneuver pair (how its paper computes RMSE), ``forward_modes`` all six with their
  probabilities.

Differences from the original code, all so that every vehicle of a scene is predicted in one pass like
GSTCN (needed for the all-vehicle table and a fair speed comparison): each vehicle's history is encoded
once from its own displacements (the original encodes neighbours relative to each target, one pass per
target); neighbours are put in grid cells by their position relative to the target at t0 (lateral cell
= round(d_lat / 3.66 m)), and two neighbours in one cell are summed; inputs and outputs use the same
parameterisation as GSTCN (displacement inputs; ``cv_residual`` means, sigma = exp, rho = tanh).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from ..gaussian import dof_of, masked_nll
from ..spec import LANE_WIDTH
from .common import (
    HasDof,
    base_tail,
    base_velocity_option,
    displacements,
    distribution_option,
    make_dof,
    maneuver_modes,
    observed_input_option,
    option,
    output_option,
    pos_scale_option,
    spec_field,
    to_params,
)

CELL_LON = 15 * 0.3048  # m, CS-LSTM's 15 ft grid cell


@dataclass
class VLSTMConfig:
    hist_steps: int = spec_field("hist_steps")
    fut_steps: int = spec_field("fut_steps")
    embedding: int = option(32, "size of the input embedding (V-LSTM, CS-LSTM)")
    encoder: int = option(64, "LSTM encoder units (V-LSTM, CS-LSTM)")
    decoder: int = option(128, "LSTM decoder units (V-LSTM, CS-LSTM)")
    output: str = output_option()
    observed_input: bool = observed_input_option()
    base_velocity: str = base_velocity_option()
    pos_scale: float = pos_scale_option()
    distribution: str = distribution_option()

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class CSLSTMConfig(VLSTMConfig):
    """V-LSTM's encoder-decoder and options, plus the social pooling and (CS-LSTM-M) the maneuvers."""
    dynamics: int = option(32, "CS-LSTM: size of the target's own dynamics encoding")
    grid_lon: int = option(13, "CS-LSTM: social grid cells along the road (15 ft each)")
    grid_lat: int = option(3, "CS-LSTM: social grid cells across the road (lanes)")
    use_maneuvers: bool = option(False, "CS-LSTM-M's maneuver classes (the cslstm-m model sets this)",
                                 flag="maneuvers")
    lat_classes: int = option(3, "CS-LSTM-M: lateral maneuver classes (keep, left, right)")
    lon_classes: int = option(2, "CS-LSTM-M: longitudinal maneuver classes (normal, braking)")
    brake_ratio: float = option(0.8, "CS-LSTM-M: braking = mean future speed below this x mean history speed")


def encode_histories(embed: nn.Linear, act: nn.Module, encoder: nn.LSTM, hist: torch.Tensor,
                     hist_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Every vehicle's own displacements (and, given ``hist_mask``, its observed flags as a third input
    channel, ``observed_input``) -> the LSTM encoder's final hidden state, [B, N, E]."""
    B, N, T, _ = hist.shape
    x = displacements(hist)
    if hist_mask is not None:
        x = torch.cat([x, hist_mask.unsqueeze(-1).to(x.dtype)], dim=-1)
    _, (h, _) = encoder(act(embed(x)).reshape(B * N, T, -1))
    return h[-1].reshape(B, N, -1)


class VLSTM(HasDof, nn.Module):
    def __init__(self, cfg: VLSTMConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or VLSTMConfig()
        self.embed = nn.Linear(2 + int(cfg.observed_input), cfg.embedding)
        self.act = nn.LeakyReLU(0.1)
        self.encoder = nn.LSTM(cfg.embedding, cfg.encoder, batch_first=True)
        self.decoder = nn.LSTM(cfg.encoder, cfg.decoder, batch_first=True)
        self.head = nn.Linear(cfg.decoder, 5)
        self.student_dof = make_dof(cfg.distribution, cfg.fut_steps)

    def forward(self, hist, hist_mask, veh_mask):
        B, N = hist.shape[:2]
        cfg = self.cfg
        h = encode_histories(self.embed, self.act, self.encoder, hist, _flags(cfg, hist_mask)).reshape(B * N, 1, -1)
        dec, _ = self.decoder(h.expand(-1, cfg.fut_steps, -1))
        out = self.head(dec).reshape(B, N, cfg.fut_steps, 5)
        tail = base_tail(hist, hist_mask, veh_mask, cfg.base_velocity)
        return to_params(out, tail, cfg.output, cfg.pos_scale) * veh_mask[..., None, None]


def _flags(cfg, hist_mask):
    """The encoder's observed-flag input: ``hist_mask`` with ``observed_input``, else none."""
    return hist_mask if cfg.observed_input else None


def maneuver_labels(hist: torch.Tensor, fut: torch.Tensor, fut_mask: torch.Tensor, brake_ratio: float = 0.8,
                    hist_mask: torch.Tensor | None = None):
    """Lateral (0 keep, 1 left, 2 right) and longitudinal (0 normal, 1 braking) classes per vehicle from the
    ground truth: lateral by the displacement at the last observed future point against half a lane width
    (lat grows to the right); braking when the mean future speed is below ``brake_ratio`` x the mean
    history speed, over the observed part of the history where ``hist_mask`` is given (a vehicle that
    entered sensor range has a filled, standing history before its first observed point: its speed from
    the whole history would read as low and hide its braking). Vehicles without any future point, and for
    the longitudinal class those seen at t0 only, get (keep, normal)."""
    F = fut.shape[2]
    steps = torch.arange(F, device=fut.device).expand_as(fut_mask)
    last = torch.where(fut_mask, steps, torch.full_like(steps, -1)).max(-1).values  # [B, N]
    has = last >= 0
    idx = last.clamp(min=0)[..., None, None].expand(-1, -1, 1, 2)
    end = fut.gather(2, idx)[:, :, 0]  # [B, N, 2]
    d = end - hist[:, :, -1]
    lat = torch.zeros_like(last)
    lat = torch.where(d[..., 1] < -LANE_WIDTH / 2, torch.ones_like(lat), lat)
    lat = torch.where(d[..., 1] > LANE_WIDTH / 2, torch.full_like(lat, 2), lat)
    # speeds in metres per step: only their ratio matters, so the rate does not
    v_fut = d.norm(dim=-1) / (last + 1).clamp(min=1)
    T = hist.shape[2]
    if hist_mask is None:
        first = torch.zeros_like(last)
    else:  # first observed history point (T - 1 where none before t0 is: no speed, label normal)
        first = torch.where(hist_mask.any(-1), hist_mask.to(torch.int8).argmax(-1), torch.full_like(last, T - 1))
    start = hist.gather(2, first[..., None, None].expand(-1, -1, 1, 2))[:, :, 0]
    v_hist = (hist[:, :, -1] - start).norm(dim=-1) / (T - 1 - first).clamp(min=1)
    lon = (v_fut < brake_ratio * v_hist).long()
    return torch.where(has, lat, 0), torch.where(has, lon, 0)


def labelled(veh_mask: torch.Tensor, fut_mask: torch.Tensor) -> torch.Tensor:
    """[B, N] the vehicles whose maneuver the cross-entropy is taught: those with a future point. One without
    any has no true maneuver (``maneuver_labels`` gives it keep / normal only as a placeholder)."""
    return veh_mask & fut_mask.any(-1)


class CSLSTM(HasDof, nn.Module):
    def __init__(self, cfg: CSLSTMConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or CSLSTMConfig()
        self.embed = nn.Linear(2 + int(cfg.observed_input), cfg.embedding)
        self.act = nn.LeakyReLU(0.1)
        self.encoder = nn.LSTM(cfg.embedding, cfg.encoder, batch_first=True)
        self.dyn = nn.Linear(cfg.encoder, cfg.dynamics)
        self.soc_conv = nn.Conv2d(cfg.encoder, cfg.encoder, 3)
        self.conv_3x1 = nn.Conv2d(cfg.encoder, 16, (3, 1))
        self.pool = nn.MaxPool2d((2, 1), padding=(1, 0))
        with torch.no_grad():
            soc = self._social(torch.zeros(1, cfg.encoder, cfg.grid_lon, cfg.grid_lat)).shape[1]
        ctx = soc + cfg.dynamics
        dec_in = ctx + (cfg.lat_classes + cfg.lon_classes if cfg.use_maneuvers else 0)
        if cfg.use_maneuvers:
            self.op_lat = nn.Linear(ctx, cfg.lat_classes)
            self.op_lon = nn.Linear(ctx, cfg.lon_classes)
        self.decoder = nn.LSTM(dec_in, cfg.decoder, batch_first=True)
        self.head = nn.Linear(cfg.decoder, 5)
        self.student_dof = make_dof(cfg.distribution, cfg.fut_steps)

    def _social(self, grid: torch.Tensor) -> torch.Tensor:
        x = self.act(self.conv_3x1(self.act(self.soc_conv(grid))))
        return self.pool(x).flatten(1)

    def grid_cells(self, hist, veh_mask):
        """Grid cell (row, col) [B, i, j] of neighbour j around target i by their positions at t0, and
        ``ok``: j is another present vehicle inside i's grid."""
        cfg = self.cfg
        N = hist.shape[1]
        p = hist[:, :, -1]  # [B, N, 2]
        rel = p.unsqueeze(1) - p.unsqueeze(2)  # [B, i, j, 2] = p_j - p_i
        # the grid's first row is the front (as in CS-LSTM): row = half - round(d_lon / cell)
        row = cfg.grid_lon // 2 - torch.round(rel[..., 0] / CELL_LON).long()
        col = cfg.grid_lat // 2 + torch.round(rel[..., 1] / LANE_WIDTH).long()
        eye = torch.eye(N, dtype=torch.bool, device=hist.device)
        ok = (veh_mask.unsqueeze(1) & veh_mask.unsqueeze(2) & ~eye & (row >= 0) & (row < cfg.grid_lon)
              & (col >= 0) & (col < cfg.grid_lat))
        return ok, row, col

    def context(self, hist, hist_mask, veh_mask) -> torch.Tensor:
        """[B, N, 80 + 32]: social context and own dynamics of every vehicle as a target."""
        cfg = self.cfg
        B, N = hist.shape[:2]
        enc = encode_histories(self.embed, self.act, self.encoder, hist, _flags(cfg, hist_mask)) * veh_mask[..., None]
        ok, row, col = self.grid_cells(hist, veh_mask)
        # only the (scene, target, neighbour) triples that fall inside a grid are touched: memory grows
        # with the number of neighbours in the grids, not with N^2 x encoding size
        b, i, j = ok.nonzero(as_tuple=True)
        cell = row[b, i, j] * cfg.grid_lat + col[b, i, j]
        return self._grid_context(enc.reshape(B * N, -1), enc[b, j], b * N + i, cell).reshape(B, N, -1)

    def _grid_context(self, enc_t, enc_n, nbr_target, nbr_cell):
        """Targets' encodings [M, E] and their neighbours' [K, E] (neighbour k in grid cell ``nbr_cell[k]``
        of target ``nbr_target[k]``) -> social context and own dynamics [M, 80 + 32]."""
        cfg = self.cfg
        cells = cfg.grid_lon * cfg.grid_lat
        grid = torch.zeros(len(enc_t) * cells, enc_t.shape[-1], dtype=enc_t.dtype, device=enc_t.device)
        grid = grid.index_add(0, nbr_target * cells + nbr_cell, enc_n)
        grid = grid.reshape(len(enc_t), cfg.grid_lon, cfg.grid_lat, -1).permute(0, 3, 1, 2)
        return torch.cat([self._social(grid), self.act(self.dyn(enc_t))], dim=-1)

    def published_inputs(self, hist, hist_mask, veh_mask):
        """The batch the published CS-LSTM code builds (its data loader): every target's own history, and
        ALL neighbour histories of all targets stacked (a vehicle that neighbours k targets appears k times:
        the published model re-encodes it for each), with the grid cell each one goes to.

        -> target hist [M, 1, T, 2], neighbour hist [1, K, T, 2], neighbour's target [K], cell [K], and what
        the targets' encoding and decoding read besides: target hist_mask [M, 1, T], neighbour hist_mask
        [1, K, T], target tail [M, 1, TAIL_STEPS, 2] (the means' base, ``base_tail``: with base_velocity
        own-or-neighbours it needs the scene, as the published loader's neighbour histories do)."""
        cfg = self.cfg
        B, N = hist.shape[:2]
        ok, row, col = self.grid_cells(hist, veh_mask)
        b, i, j = ok.nonzero(as_tuple=True)
        tb, ti = veh_mask.nonzero(as_tuple=True)
        target_of = torch.full((B, N), -1, dtype=torch.long, device=hist.device)
        target_of[tb, ti] = torch.arange(len(tb), device=hist.device)
        tail = base_tail(hist, hist_mask, veh_mask, cfg.base_velocity)
        return (hist[tb, ti].unsqueeze(1), hist[b, j].unsqueeze(0), target_of[b, i],
                row[b, i, j] * cfg.grid_lat + col[b, i, j], hist_mask[tb, ti].unsqueeze(1),
                hist_mask[b, j].unsqueeze(0), tail[tb, ti].unsqueeze(1))

    def forward_published(self, target_hist, nbr_hist, nbr_target, nbr_cell, target_mask, nbr_mask, target_tail):
        """CS-LSTM as its published code runs a batch (``published_inputs``): encode the targets and the
        stacked neighbour histories in two LSTM calls, scatter the neighbour encodings into each target's
        grid (the published ``masked_scatter_``; here ``index_add`` at the cells), social convolution,
        decode the targets only. Means and sigmas are those of :meth:`forward` for the same vehicles."""
        cfg = self.cfg
        enc_t = encode_histories(self.embed, self.act, self.encoder, target_hist, _flags(cfg, target_mask))[:, 0]
        enc_n = encode_histories(self.embed, self.act, self.encoder, nbr_hist, _flags(cfg, nbr_mask))[0] \
            if nbr_hist.shape[1] else enc_t[:0]  # [K, E]; no target has a neighbour in its grid: K = 0
        ctx = self._grid_context(enc_t, enc_n, nbr_target, nbr_cell).unsqueeze(1)  # [M, 1, C]
        if not cfg.use_maneuvers:
            return self.decode(ctx, target_tail)[:, 0]
        p_lat, p_lon = self.maneuver_probs(ctx)
        return self.decode(ctx, target_tail, p_lat.argmax(-1), p_lon.argmax(-1))[:, 0]

    def decode(self, ctx, tail, lat=None, lon=None):
        """Context [B, N, C] (+ maneuvers) -> params [B, N, F, 5], the means placed on ``tail``
        (``base_tail``: the last history points, or the base-velocity line)."""
        cfg = self.cfg
        B, N, _ = ctx.shape
        if cfg.use_maneuvers:
            ctx = torch.cat([ctx, nn.functional.one_hot(lat, cfg.lat_classes).to(ctx.dtype),
                             nn.functional.one_hot(lon, cfg.lon_classes).to(ctx.dtype)], dim=-1)
        dec, _ = self.decoder(ctx.reshape(B * N, 1, -1).expand(-1, cfg.fut_steps, -1))
        out = self.head(dec).reshape(B, N, cfg.fut_steps, 5)
        return to_params(out, tail, cfg.output, cfg.pos_scale)

    def tail(self, hist, hist_mask, veh_mask):
        return base_tail(hist, hist_mask, veh_mask, self.cfg.base_velocity)

    def maneuver_probs(self, ctx):
        return torch.softmax(self.op_lat(ctx), -1), torch.softmax(self.op_lon(ctx), -1)

    def forward(self, hist, hist_mask, veh_mask):
        ctx = self.context(hist, hist_mask, veh_mask)
        tail = self.tail(hist, hist_mask, veh_mask)
        if not self.cfg.use_maneuvers:
            return self.decode(ctx, tail) * veh_mask[..., None, None]
        p_lat, p_lon = self.maneuver_probs(ctx)
        return self.decode(ctx, tail, p_lat.argmax(-1), p_lon.argmax(-1)) * veh_mask[..., None, None]

    def forward_modes(self, hist, hist_mask, veh_mask):
        """All lateral x longitudinal modes: params [M, B, N, F, 5] and probabilities [M, B, N]."""
        if not self.cfg.use_maneuvers:
            raise ValueError("forward_modes needs a CS-LSTM with use_maneuvers=True (CS-LSTM-M)")
        ctx = self.context(hist, hist_mask, veh_mask)
        tail = self.tail(hist, hist_mask, veh_mask)
        p_lat, p_lon = self.maneuver_probs(ctx)
        return maneuver_modes(lambda lat, lon: self.decode(ctx, tail, lat, lon), p_lat, p_lon)

    def training_loss(self, batch) -> torch.Tensor:
        """CS-LSTM-M's loss (``training.loss`` takes it only for a model with maneuvers; a plain CS-LSTM trains
        with the masked NLL of its forward): NLL of the trajectory under the true maneuvers + cross-entropy of
        the maneuver heads over the vehicles with a future point (``labelled``)."""
        if not self.cfg.use_maneuvers:
            raise ValueError("training_loss is the loss of a CS-LSTM with maneuvers (CS-LSTM-M)")
        hist, hm, vm = batch.inputs
        ctx = self.context(hist, hm, vm)
        lat, lon = maneuver_labels(hist, batch.fut, batch.fut_mask, self.cfg.brake_ratio, hm)
        nll = masked_nll(self.decode(ctx, self.tail(hist, hm, vm), lat, lon), batch.fut, batch.fut_mask,
                         dof_of(self))
        w = labelled(vm, batch.fut_mask).to(ctx.dtype)
        ce = (nn.functional.cross_entropy(self.op_lat(ctx).flatten(0, 1), lat.flatten(), reduction="none")
              + nn.functional.cross_entropy(self.op_lon(ctx).flatten(0, 1), lon.flatten(), reduction="none"))
        return nll + (ce * w.flatten()).sum() / w.sum().clamp(min=1)
