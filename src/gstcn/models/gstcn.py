"""GSTCN (Sheng et al., IEEE T-ITS), section III and IV-C of ../shared/paper/gstcn-paper.tex.

Shapes (B scenes, N vehicles incl. padding, T history points, F future points, C' = 32 channels):
  inputs V [B, 2, T, N] (4 channels with inputs='both') -> 1x1 conv embedding [B, C', T, N]
  -> spatial graph convolution with the normalised weighted adjacency, per time step  [B, C', T, N]
  -> transpose to [B, T, C', N] -> TDE: 3x3 convolutions with T input channels and F output channels,
     then F -> F with residual connections (5 layers)  [B, F, C', N]
  -> per vehicle (shared weights) GRU encoder over the F steps and GRU decoder  [B*N, F, H]
  -> dropout 0.5, linear to (mu_x, mu_y, sigma_x, sigma_y, rho).

Choices where the paper is silent (README, "Model choices"):
  * inputs are per-step displacements (metres per history step) by default (``inputs='displacement'``);
    ``inputs='position'`` feeds positions relative to the scene origin divided by ``pos_scale``, and
    ``inputs='both'`` the two side by side (the paper's V holds coordinates; displacements alone leave the
    layers no way to tell a neighbour ahead from one behind: the edge weights depend on distance only);
  * the adjacency always uses the absolute positions (metres) at each history step;
  * the decoder GRU is fed the encoder's output sequence and starts from the encoder's final state;
  * the means are offsets, in units of ``pos_scale`` metres, from a constant-velocity extrapolation of each
    vehicle's last 0.4 s (``output='cv_residual'``, default) or from its last position (``output='offset'``);
    sigma = exp(.) in metres (clamped), rho = tanh(.) scaled into (-1, 1).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from .common import (
    BASE_VELOCITIES,
    TAIL_STEPS,
    HasDof,
    JitterTilt,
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

INPUTS = ("displacement", "position", "both")
GRAPHS = ("undirected", "front-rear")


@dataclass
class GSTCNConfig:
    hist_steps: int = spec_field("hist_steps")
    fut_steps: int = spec_field("fut_steps")
    channels: int = option(32, "channels of the embedding, graph convolution and TDE")
    gcn_layers: int = option(1, "graph convolution layers")
    tde_layers: int = option(5, "TDE convolution layers")
    hidden: int = option(32, "GRU hidden units")
    dropout: float = option(0.5, "dropout before the output layer")
    adjacency: str = option("reciprocal", "edge weights: reciprocal distance (paper), distance or ones (ablation)",
                            choices=("reciprocal", "distance", "ones"))
    graph: str = option("undirected", "graph convolution over every vehicle at once (undirected: the paper's) or "
                        "over the vehicles ahead and those behind separately (front-rear: two row-normalised "
                        "adjacencies, their outputs side by side into the layer)", choices=GRAPHS)
    use_gcn: bool = option(True, "the graph convolution (--no-gcn: ablation)", flag="gcn")
    edge_dropout: float = option(0.0, "in training only: each edge of the graph (a pair of vehicles at one history "
                                 "step, both directions) dropped with this probability before the degree "
                                 "normalisation (DropEdge), so the graph cannot learn a scene's exact neighbour "
                                 "configuration; prediction unchanged")
    use_tde: bool = option(True, "the temporal dependency extractor (--no-tde: ablation)", flag="tde")
    use_gru: bool = option(True, "the GRU encoder-decoder (--no-gru: ablation)", flag="gru")
    inputs: str = option("displacement", "per-step displacements, positions relative to the scene origin, or "
                         "both (4 input channels)", choices=INPUTS)
    observed_input: bool = observed_input_option()
    base_velocity: str = base_velocity_option()
    output: str = output_option()
    distribution: str = distribution_option()
    pos_scale: float = pos_scale_option()
    min_distance: float = option(1.0, "m: coincident vehicles get edge weight 1/min_distance, never inf")
    use_maneuvers: bool = option(False, "maneuver classes (GSTCN: lateral keep / left / right x longitudinal "
                                 "normal / braking, as CS-LSTM-M's): the decoder conditioned on them, trained on "
                                 "the true ones; forward gives the most probable one's trajectory, forward_modes "
                                 "all with their probabilities (for CS-LSTM: the cslstm-m model)", flag="maneuvers")
    lat_classes: int = option(3, "maneuvers: lateral classes (keep, left, right)")
    lon_classes: int = option(2, "maneuvers: longitudinal classes (normal, braking)")
    brake_ratio: float = option(0.8, "maneuvers: braking = mean future speed below this x mean history speed")

    def to_dict(self) -> dict:
        return asdict(self)


def adjacency(pos: torch.Tensor, valid: torch.Tensor, kind: str = "reciprocal",
              min_distance: float = 1.0) -> torch.Tensor:
    """Normalised weighted adjacency per time step, vectorised over the batch.

    pos [B, T, N, 2] (metres), valid [B, T, N] (bool: vehicle present at that step).
    A_t[i, j] = w(d_ij) for i != j with both present, 0 otherwise; A_hat = A + I on present vehicles;
    returns Lambda^-1/2 A_hat Lambda^-1/2 (rows/columns of absent or padded vehicles are all zero).
    """
    a_hat = _weights(pos, valid, kind, min_distance)
    inv = _inv_sqrt_degree(a_hat)
    return inv.unsqueeze(-1) * a_hat * inv.unsqueeze(-2)


def _weights(pos, valid, kind, min_distance):
    """A_hat = A + I (unnormalised) [B, T, N, N]."""
    # explicit per-coordinate differences rather than torch.cdist: exact for large N (cdist switches to a
    # matrix-product form that loses precision), fast, and exportable to ONNX
    x, y = pos[..., 0], pos[..., 1]
    dx = x.unsqueeze(-1) - x.unsqueeze(-2)
    dy = y.unsqueeze(-1) - y.unsqueeze(-2)
    d2 = dx * dx + dy * dy
    if kind == "reciprocal":
        w = torch.rsqrt(d2.clamp(min=min_distance * min_distance))  # 1 / max(d, min_distance)
    elif kind == "distance":
        w = d2.sqrt()
    elif kind == "ones":
        w = torch.ones_like(d2)
    else:
        raise ValueError(f"unknown adjacency {kind!r}; use 'reciprocal', 'distance' or 'ones'")
    v = valid.to(pos.dtype)
    eye = _eye(pos.shape[-2], pos)
    # off-diagonal weights between present vehicles, 1 on the diagonal of present vehicles (arithmetic
    # rather than masked_fill: the same values, and onnxruntime's broadcast Where took 0.2 ms at N = 120)
    return (w * (1.0 - eye) + eye) * (v.unsqueeze(-1) * v.unsqueeze(-2))


def _eye(n: int, like: torch.Tensor) -> torch.Tensor:
    """The N x N identity in ``like``'s dtype and device (not torch.eye: onnxruntime has no boolean EyeLike)."""
    ar = torch.arange(n, device=like.device)
    return (ar.unsqueeze(-1) == ar.unsqueeze(0)).to(like.dtype)


def drop_edges(a_hat: torch.Tensor, p: float) -> torch.Tensor:
    """``edge_dropout``: A_hat [B, T, N, N] with each off-diagonal pair {i, j} zeroed with probability ``p``
    (one draw per pair and step, so the graph stays undirected); the self loops are kept."""
    n = a_hat.shape[-1]
    keep = (torch.rand(a_hat.shape, device=a_hat.device) >= p).triu(1)
    keep = keep | keep.transpose(-1, -2) | torch.eye(n, dtype=torch.bool, device=a_hat.device)
    return a_hat * keep.to(a_hat.dtype)


def front_rear(a_hat: torch.Tensor, lon: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``graph='front-rear'``: A_hat [B, T, N, N] split into the vehicles ahead (lon_j > lon_i) and the rest
    (behind, level with), each with the self loop and row-normalised: row i of each is a weighted mean over
    vehicle i and its neighbours on that side. lon [B, T, N] (m, along the road).

    With the paper's one undirected graph a vehicle's graph feature is the same whether a neighbour is
    ahead or behind (the weights depend on distance only), so only the TDE, which reads neighbouring vehicle
    indices, can tell the leader from the follower; here the graph itself can."""
    ahead = (lon.unsqueeze(-2) > lon.unsqueeze(-1)).to(a_hat.dtype)  # [.., i, j]: j ahead of i (never i itself)
    out = []
    for side in (ahead + _eye(a_hat.shape[-1], a_hat), 1.0 - ahead):  # each with the self loop
        a = a_hat * side
        deg = a.sum(-1, keepdim=True)
        out.append(torch.where(deg > 0, a / deg.clamp(min=1e-12), torch.zeros_like(a)))
    return out[0], out[1]


def _inv_sqrt_degree(a_hat):
    deg = a_hat.sum(-1)
    return torch.where(deg > 0, deg.clamp(min=1e-12).rsqrt(), torch.zeros_like(deg))


def _drop_unused_gcn(state_dict, prefix, *_):
    """--no-gcn checkpoints written before the ablation left its layers out hold their unused weights."""
    for k in [k for k in state_dict if k.startswith((prefix + "gcn.", prefix + "gcn_act."))]:
        del state_dict[k]


class GSTCN(HasDof, nn.Module):
    def __init__(self, cfg: GSTCNConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or GSTCNConfig()
        c, T, F = cfg.channels, cfg.hist_steps, cfg.fut_steps
        if cfg.inputs not in INPUTS:
            raise ValueError(f"unknown inputs {cfg.inputs!r}; use one of {', '.join(INPUTS)}")
        if not 0.0 <= cfg.edge_dropout < 1.0:
            raise ValueError(f"edge_dropout {cfg.edge_dropout}: a probability in [0, 1)")
        if cfg.graph not in GRAPHS:
            raise ValueError(f"unknown graph {cfg.graph!r}; use one of {', '.join(GRAPHS)}")
        if cfg.base_velocity not in BASE_VELOCITIES:
            raise ValueError(f"unknown base_velocity {cfg.base_velocity!r}; use one of {', '.join(BASE_VELOCITIES)}")
        self.embed = nn.Conv2d((4 if cfg.inputs == "both" else 2) + int(cfg.observed_input), c, kernel_size=1)
        gcn_layers = cfg.gcn_layers if cfg.use_gcn else 0  # --no-gcn: no unused layers in the model or its size
        sides = 2 if cfg.graph == "front-rear" else 1  # front-rear: the two sides' features side by side
        self.gcn = nn.ModuleList([nn.Conv2d(sides * c, c, kernel_size=1) for _ in range(gcn_layers)])
        self.gcn_act = nn.ModuleList([nn.PReLU() for _ in range(gcn_layers)])
        if not cfg.use_gcn:
            self._register_load_state_dict_pre_hook(_drop_unused_gcn)
        if cfg.use_tde:
            self.tde = nn.ModuleList([nn.Conv2d(T if i == 0 else F, F, 3, padding=1) for i in range(cfg.tde_layers)])
            self.tde_act = nn.ModuleList([nn.PReLU() for _ in range(cfg.tde_layers)])
        else:  # without TDE the past steps are mapped to the future steps by one linear layer over time
            self.time_map = nn.Linear(T, F)
        h = cfg.hidden
        if cfg.use_maneuvers and not cfg.use_gru:
            raise ValueError("maneuvers condition the GRU decoder: not with --no-gru")
        if cfg.use_gru:
            self.encoder = nn.GRU(c, h, batch_first=True)
            # with maneuvers the decoder also reads the one-hot classes at every step, as CS-LSTM-M's does
            self.decoder = nn.GRU(h + (cfg.lat_classes + cfg.lon_classes if cfg.use_maneuvers else 0), h,
                                  batch_first=True)
            out_in = h
            if cfg.use_maneuvers:  # the classes from the encoder's final state: the vehicle's whole context
                self.op_lat = nn.Linear(h, cfg.lat_classes)
                self.op_lon = nn.Linear(h, cfg.lon_classes)
        else:
            out_in = c
        self.drop = nn.Dropout(cfg.dropout)
        self.head = nn.Linear(out_in, 5)
        self.student_dof = make_dof(cfg.distribution, F, per_vehicle_ok=True)  # Student-t dof (HasDof.dof)
        if self.student_dof is not None and self.student_dof.per_vehicle:
            if cfg.use_maneuvers:
                raise ValueError("--distribution student-t-vehicle: not with --maneuvers (one dof per vehicle "
                                 "and step, not per maneuver)")
            # the offset of each vehicle-step's log(dof - 2) from the step's learned base, read from the same
            # decoder features as the five outputs; zero at the start, so training starts from one t per step
            self.dof_head = nn.Linear(out_in, 1)
            nn.init.zeros_(self.dof_head.weight)
            nn.init.zeros_(self.dof_head.bias)
        # the near horizons' covariance tilted by each vehicle's history jitter: the identity until
        # ``gstcn calibrate --held-out`` sets it (models.common.JitterTilt)
        self.jitter_tilt = JitterTilt(F)

    def features(self, hist: torch.Tensor, hist_mask: torch.Tensor) -> torch.Tensor:
        """hist [B, N, T, 2] relative to the scene origin, hist_mask [B, N, T] -> V [B, C_in, T, N]."""
        if self.cfg.inputs == "displacement":
            x = displacements(hist)
        elif self.cfg.inputs == "position":
            x = hist / self.cfg.pos_scale
        else:  # both: the displacement says how a vehicle moves, the position where it is among the others
            x = torch.cat([displacements(hist), hist / self.cfg.pos_scale], dim=-1)
        if self.cfg.observed_input:  # without it a filled history (displacement 0) looks like a stopped vehicle
            x = torch.cat([x, hist_mask.unsqueeze(-1).to(x.dtype)], dim=-1)
        return x.permute(0, 3, 2, 1)

    def temporal(self, x: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        """Past steps -> future steps: the TDE (3x3 convolutions with residuals) or, without it, one linear
        layer over time. x [B, T, C, N], keep [B, 1, 1, N] -> [B, F, C, N]."""
        if not self.cfg.use_tde:
            return self.time_map(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        for i, (conv, act) in enumerate(zip(self.tde, self.tde_act)):
            y = act(conv(x)) * keep
            x = y if i == 0 else x + y
        return x

    def forward(self, hist: torch.Tensor, hist_mask: torch.Tensor, veh_mask: torch.Tensor) -> torch.Tensor:
        """hist [B, N, T, 2] (m, relative to the scene origin), hist_mask [B, N, T], veh_mask [B, N]
        -> [B, N, F, 5]: mu_x, mu_y (m, same frame as hist), sigma_x, sigma_y (m), rho."""
        B, N = hist.shape[:2]
        if self.student_dof is not None and self.student_dof.per_vehicle:
            return self.forward_dof(hist, hist_mask, veh_mask)[0]
        out = self.vehicle_stage(self.scene_stage(hist, hist_mask, veh_mask), self.tail(hist, hist_mask, veh_mask))
        return self.jitter_tilt(out.reshape(B, N, self.cfg.fut_steps, 5), hist, hist_mask)

    def forward_dof(self, hist: torch.Tensor, hist_mask: torch.Tensor, veh_mask: torch.Tensor):
        """A ``student-t-vehicle`` model's prediction: params [B, N, F, 5] as ``forward`` and the degrees of
        freedom of each vehicle and step [B, N, F] (``gaussian.predict_with_dof`` calls it)."""
        if self.student_dof is None or not self.student_dof.per_vehicle:
            raise ValueError("forward_dof needs a GSTCN with --distribution student-t-vehicle")
        B, N = hist.shape[:2]
        dec = self._decoded(self.scene_stage(hist, hist_mask, veh_mask))
        params = self._output(dec, self.tail(hist, hist_mask, veh_mask))
        dof = self.student_dof(self.dof_head(self.drop(dec)).squeeze(-1))
        params = self.jitter_tilt(params.reshape(B, N, self.cfg.fut_steps, 5), hist, hist_mask)
        return params, dof.reshape(B, N, self.cfg.fut_steps)

    def tail(self, hist: torch.Tensor, hist_mask: torch.Tensor, veh_mask: torch.Tensor) -> torch.Tensor:
        """The per-vehicle input of ``vehicle_stage`` besides the features: [B*N, TAIL_STEPS, 2], the last
        history points, or with ``base_velocity='own-or-neighbours'`` three points on a
        line through the last position with the base velocity (the output layer reads only the last point
        and the velocity between the first and the last)."""
        B, N = hist.shape[:2]
        return base_tail(hist, hist_mask, veh_mask, self.cfg.base_velocity, self.cfg.min_distance).reshape(
            B * N, TAIL_STEPS, 2)

    def scene_stage(self, hist: torch.Tensor, hist_mask: torch.Tensor, veh_mask: torch.Tensor) -> torch.Tensor:
        """Everything that mixes vehicles: embedding, graph convolution, TDE -> per vehicle features
        [B*N, F, C]. What follows (``vehicle_stage``) treats every vehicle on its own, so the deployed
        runner can split it across threads (``deploy.export.OnnxPredictor(workers=...)``)."""
        return self.temporal_stage(self.spatial_stage(hist, hist_mask, veh_mask), veh_mask)

    def spatial_stage(self, hist: torch.Tensor, hist_mask: torch.Tensor, veh_mask: torch.Tensor) -> torch.Tensor:
        """The scene stage's first part, per time step: embedding and graph convolution -> [B, T, C, N]
        (the TDE's layout: time steps as its channels)."""
        cfg = self.cfg
        B, N, T, _ = hist.shape
        valid = hist_mask & veh_mask.unsqueeze(-1)
        # padded vehicles are kept at exactly zero after every layer, so that for the TDE's 3x3 kernels
        # (which mix neighbouring vehicle indices) padding looks like the convolution's own zero border:
        # a scene gives the same outputs whatever else is padded into its batch
        keep = veh_mask.to(hist.dtype).view(B, 1, 1, N)
        x = self.embed(self.features(hist, hist_mask)) * keep  # [B, C, T, N]
        if cfg.use_gcn:
            pos = hist.transpose(1, 2)  # [B, T, N, 2]
            a_hat = _weights(pos, valid.transpose(1, 2), cfg.adjacency, cfg.min_distance)
            if self.training and cfg.edge_dropout > 0:
                a_hat = drop_edges(a_hat, cfg.edge_dropout)
            if cfg.graph == "front-rear":
                sides = [a.transpose(-1, -2) for a in front_rear(a_hat, pos[..., 0])]

                def aggregate(x):  # the two sides' weighted means, side by side as channels
                    return torch.cat([torch.matmul(x.transpose(1, 2), a).transpose(1, 2) for a in sides], dim=1)
            else:
                # Lambda^-1/2 A_hat Lambda^-1/2 X computed as inv * (A_hat @ (inv * X)): the normalised
                # matrix is never materialised
                inv = _inv_sqrt_degree(a_hat).unsqueeze(1)  # [B, 1, T, N]

                def aggregate(x):
                    return torch.matmul((x * inv).transpose(1, 2), a_hat.transpose(-1, -2)).transpose(1, 2) * inv
            for conv, act in zip(self.gcn, self.gcn_act):
                x = act(conv(aggregate(x))) * keep
        return x.transpose(1, 2)

    def centre_stage(self, hist: torch.Tensor, hist_mask: torch.Tensor, veh_mask: torch.Tensor,
                     centre: torch.Tensor) -> torch.Tensor:
        """``scene_stage``'s features of one vehicle per scene, ``centre`` [B] (its index): [B, F, C], the
        rows ``scene_stage(...).view(B, N, F, C)[arange(B), centre]``. Each of the TDE's L layers reaches one
        vehicle index further (3x3 kernels over channels and vehicles), so only the 2L + 1 indices around a
        centre go through it, with zeros beyond the scene as the convolution's own border: for the online
        predictor's scene mode, which needs every scene's centre alone (the TDE is most of the FLOPs)."""
        x = self.spatial_stage(hist, hist_mask, veh_mask)  # [B, T, C, N]
        B, T, C, N = x.shape
        reach = len(self.tde) if self.cfg.use_tde else 0
        width = 2 * reach + 1
        rows = torch.arange(B, device=x.device)
        centre = centre.to(x.device, torch.int64)  # (gather takes int64; numpy gives int32 on some platforms)
        if width >= N:
            return self.temporal_stage(x, veh_mask).view(B, N, self.cfg.fut_steps, C)[rows, centre]
        pad = nn.functional.pad
        take = centre.view(B, 1) + torch.arange(width, device=x.device).view(1, width)  # the window, padded indices
        xw = torch.gather(pad(x, (reach, reach)), 3, take.view(B, 1, 1, width).expand(B, T, C, width))
        vw = torch.gather(pad(veh_mask.to(x.dtype), (reach, reach)), 1, take) > 0
        return self.temporal_stage(xw, vw).view(B, width, self.cfg.fut_steps, C)[:, reach]

    def temporal_stage(self, x: torch.Tensor, veh_mask: torch.Tensor) -> torch.Tensor:
        """The scene stage's second part: the TDE, x [B, T, C, N] -> per vehicle sequences [B*N, F, C]."""
        B, N = veh_mask.shape
        x = self.temporal(x, veh_mask.to(x.dtype).view(B, 1, 1, N))  # [B, F, C, N]
        return x.permute(0, 3, 1, 2).reshape(B * N, self.cfg.fut_steps, self.cfg.channels)

    def vehicle_stage(self, seq: torch.Tensor, tail: torch.Tensor) -> torch.Tensor:
        """Per vehicle, shared weights: GRU encoder-decoder and output layer. seq [M, F, C] from
        ``scene_stage``, tail [M, TAIL_STEPS, 2] the vehicles' last history points -> [M, F, 5] (with
        maneuvers: the most probable maneuver's)."""
        if not self.cfg.use_gru or not self.cfg.use_maneuvers:
            return self._output(self._decoded(seq), tail)
        enc, h = self.encoder(seq)
        p_lat, p_lon = self.maneuver_probs(h[-1])
        return self._decode(enc, h, tail, p_lat.argmax(-1), p_lon.argmax(-1))

    def _decoded(self, seq: torch.Tensor) -> torch.Tensor:
        """The features the output layer reads, of a model without maneuvers: the GRU decoder's [M, F, H], or
        ``seq`` itself without the GRU (what the per-vehicle dof head reads too)."""
        return self.decoder(*self.encoder(seq))[0] if self.cfg.use_gru else seq

    def _output(self, seq: torch.Tensor, tail: torch.Tensor) -> torch.Tensor:
        out = self.head(self.drop(seq))
        return to_params(out.unsqueeze(0), tail.unsqueeze(0), self.cfg.output, self.cfg.pos_scale)[0]

    def maneuver_probs(self, h: torch.Tensor):
        """The encoder's final state [M, H] -> lateral [M, lat_classes] and longitudinal [M, lon_classes]
        probabilities."""
        return torch.softmax(self.op_lat(h), -1), torch.softmax(self.op_lon(h), -1)

    def _decode(self, enc, h, tail, lat, lon) -> torch.Tensor:
        """The decoder and output layer under the maneuvers ``lat``, ``lon`` [M] (class indices) -> [M, F, 5]."""
        cfg = self.cfg
        # one-hot as a comparison with the class indices (exports to ONNX as plain Equal / Cast)
        hot = [(c.unsqueeze(-1) == torch.arange(n, device=c.device)).to(enc.dtype)
               for c, n in ((lat, cfg.lat_classes), (lon, cfg.lon_classes))]
        cond = torch.cat(hot, -1).unsqueeze(1).expand(-1, enc.shape[1], -1)
        return self._output(self.decoder(torch.cat([enc, cond], -1), h)[0], tail)

    def _encoded(self, hist, hist_mask, veh_mask):
        seq = self.scene_stage(hist, hist_mask, veh_mask)
        enc, h = self.encoder(seq)
        return enc, h, self.tail(hist, hist_mask, veh_mask)

    def forward_modes(self, hist: torch.Tensor, hist_mask: torch.Tensor, veh_mask: torch.Tensor):
        """Every lateral x longitudinal maneuver: params [M, B, N, F, 5] and probabilities [M, B, N] (M = 6)."""
        cfg = self.cfg
        if not cfg.use_maneuvers:
            raise ValueError("forward_modes needs a GSTCN with maneuvers (--maneuvers)")
        B, N = hist.shape[:2]
        enc, h, tail = self._encoded(hist, hist_mask, veh_mask)
        p_lat, p_lon = self.maneuver_probs(h[-1])  # per vehicle [B*N, classes]
        params, probs = maneuver_modes(lambda lat, lon: self._decode(enc, h, tail, lat, lon), p_lat, p_lon)
        return self.jitter_tilt(params.reshape(-1, B, N, cfg.fut_steps, 5), hist, hist_mask), probs.reshape(-1, B, N)

    def training_loss(self, batch) -> torch.Tensor:
        """CS-LSTM-M's loss, for a GSTCN with maneuvers (``training.loss`` takes it only then; a plain GSTCN
        trains with the masked NLL of its forward): the NLL of the trajectory decoded under the true maneuvers
        (``baselines.maneuver_labels``, from the ground-truth future) plus the cross-entropy of both class
        heads over the vehicles with a future point (``baselines.labelled``)."""
        from ..gaussian import dof_of, masked_nll
        from .baselines import labelled, maneuver_labels

        if not self.cfg.use_maneuvers:
            raise ValueError("training_loss is the loss of a GSTCN with maneuvers (--maneuvers)")
        hist, hm, vm = batch.inputs
        B, N = hist.shape[:2]
        enc, h, tail = self._encoded(hist, hm, vm)
        lat, lon = maneuver_labels(hist, batch.fut, batch.fut_mask, self.cfg.brake_ratio, hm)
        p = self._decode(enc, h, tail, lat.flatten(), lon.flatten()).reshape(B, N, self.cfg.fut_steps, 5)
        nll = masked_nll(p, batch.fut, batch.fut_mask, dof_of(self))
        w = labelled(vm, batch.fut_mask).flatten().to(enc.dtype)
        ce = (nn.functional.cross_entropy(self.op_lat(h[-1]), lat.flatten(), reduction="none")
              + nn.functional.cross_entropy(self.op_lon(h[-1]), lon.flatten(), reduction="none"))
        return nll + (ce * w).sum() / w.sum().clamp(min=1)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
