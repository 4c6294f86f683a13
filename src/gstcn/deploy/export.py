"""Optimised and exported inference paths, each a drop-in predictor with GSTCN's interface.

  eager        the vectorised PyTorch model (``GSTCN.forward``)
  torchscript  ``torch.jit.trace`` of it (saved with ``torch.jit.save``; loads without this package)
  compile      ``torch.compile`` (inductor; needs a C++ compiler; compiles per input shape)
  onnx         ONNX file (opset 17, dynamic batch and vehicle axes) run by onnxruntime
  onnx-parallel  the same file, its per-vehicle stage split across one worker thread per core
  onnx-fused   the TDE in onnxruntime between the package's C++ kernels for the rest (``deploy.fused``)
  fused        every stage on the package's C++ kernels, the TDE's convolutions too (no onnxruntime)
  fused-winograd  the same with the TDE's convolutions by Winograd F(4,3) along the rows (fp32, half the
               TDE's multiply-adds)
  fused-amx    the same with the TDE and the GRUs' products on the CPU's AMX tile unit in split bf16 (hi + lo;
               ~fp32 accuracy)
  eager-bf16, onnx-int8  reduced precision (bf16 autocast; static int8 QDQ), held to REDUCED_TOLERANCE
  (as fused-amx is)

Every path is checked against eager with :func:`max_mean_difference` (the tests, and ``gstcn export`` on
every file it writes): the means agree to ``MEAN_TOLERANCE`` metres. Exported files carry the model's scene
spec (ONNX metadata ``gstcn.spec``, TorchScript extra file ``gstcn_spec.json``), which the runners here
expose as ``.spec`` so the online predictor and replay read histories as the model was trained.
"""
from __future__ import annotations

import json
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch

from ..gaussian import fixed_dof
from ..models.common import apply_tilt, has_maneuvers, tilt_from, tilt_of
from ..spec import DEFAULT_SPEC, SceneSpec, spec_of
from .common import MethodModule, carry_dof, cpu_flags, example_inputs
from .common import trace_onnx as _trace_onnx

BACKENDS = ("eager", "torchscript", "compile", "onnx", "onnx-parallel", "onnx-fused", "fused", "fused-winograd",
            "fused-amx", "eager-bf16", "onnx-int8")
# largest |mu_path - mu_eager| (m) each reduced-precision path is held to (tests/test_deploy.py); fused-amx
# (split bf16, ~2^-16 per product) gave 2e-4 m on the recipe's model at 120 vehicles. Measured on
# the recipe's model, all 205 US-101 test scenes (README, Performance): bf16 0.25 m (RMSE -0.1%), int8 2.4 m
# (RMSE +1.5% at 1 s): bf16 keeps the RMSE within 1%, int8 does not.
REDUCED_TOLERANCE = {"eager-bf16": 0.5, "onnx-int8": 5.0, "fused-amx": 1e-3}
# the kernel paths (deploy/fused.py) and where each runs the TDE
FUSED_TDE = {"onnx-fused": "onnx", "fused": "kernel", "fused-winograd": "winograd", "fused-amx": "amx"}
MEAN_TOLERANCE = 1e-4  # m, largest |mu_path - mu_eager| over all vehicles and steps (float32 paths)
SIGMA_TOLERANCE = 1e-4  # largest |sigma_path / sigma_eager - 1| (float32 paths)
INPUT_NAMES = ["hist", "hist_mask", "veh_mask"]
SPEC_KEY = "gstcn.spec"  # ONNX metadata: the model's scene spec as JSON
SPEC_FILE = "gstcn_spec.json"  # the same in a TorchScript file's extra files
DOF_KEY = "gstcn.dof"  # ONNX metadata: a Student-t model's degrees of freedom per future step (JSON list)
DOF_FILE = "gstcn_dof.json"  # the same in a TorchScript file's extra files ("" for Gaussian models)
# ONNX metadata of a model calibrated with a jitter tilt (models.common.JitterTilt), JSON {"slope": [F],
# "log_ref": x}: the graph's params have it (its last nodes, _append_tilt); what the file is cut into for
# parallel workers ends before them, and OnnxPredictor applies it from here. (A TorchScript file has the
# tilt in its traced graph.)
TILT_KEY = "gstcn.jitter_tilt"


def _dof_json(model) -> str:
    dof = fixed_dof(model)
    return "" if dof is None else json.dumps(dof.tolist())


def export_onnx(model, path: str | Path, opset: int = 17) -> Path:
    """One ONNX file with GSTCN's interface (hist, hist_mask, veh_mask -> params [B, N, F, 5]).

    GSTCN is exported as its two stages joined in one graph (``_staged_graph``): the tensors between them
    keep the names ``vehicle_features`` / ``vehicle_tail`` / ``vehicle_params``, so that
    ``OnnxPredictor(workers=k)`` can cut the file and run the per-vehicle stage on k threads. Any other
    predictor (the baselines) is exported as one traced forward pass."""
    import onnx
    from onnx import helper

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    spec = spec_of(model)
    dof = _dof_json(model)  # first: a model whose dof come per vehicle is refused before the export
    if hasattr(model, "scene_stage"):
        proto = _staged_graph(model, opset)
    else:
        dyn = {name: {0: "scenes", 1: "vehicles"} for name in INPUT_NAMES + ["params"]}
        proto = _trace_onnx(model, example_inputs(12, spec=spec), INPUT_NAMES, ["params"], dyn, opset)
    props = {p.key: p.value for p in proto.metadata_props}
    props |= {SPEC_KEY: spec.to_json(), "gstcn.arch": getattr(model, "arch", "")}
    if dof:
        props[DOF_KEY] = dof
    tilt = tilt_of(model)
    if tilt is not None:
        if not hasattr(model, "scene_stage"):  # a traced forward has it in its graph already
            raise ValueError("a jitter tilt is exported with GSTCN's staged graph only")
        props[TILT_KEY] = json.dumps({"slope": tilt.slope.tolist(), "log_ref": float(tilt.log_ref)})
    helper.set_model_props(proto, props)
    tmp = path.with_name(f".{path.name}.tmp")
    onnx.save(proto, str(tmp))
    tmp.replace(path)  # atomic: a half-written model file never sits under the final name
    return path


STAGE_OUTPUTS = ["vehicle_features", "vehicle_tail"]  # scene stage -> per-vehicle stage
VEHICLE_OUTPUT = "vehicle_params"  # [B*N, F, 5], reshaped to params [B, N, F, 5] at the end of the graph
STAGED_KEY = "gstcn.stages"  # model metadata: present where the file can be cut into its two stages


class _SceneStage(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, hist, hist_mask, veh_mask):
        return self.model.scene_stage(hist, hist_mask, veh_mask), self.model.tail(hist, hist_mask, veh_mask)


def _staged_graph(model, opset: int):
    """Scene stage and per-vehicle stage traced separately, joined with ``onnx.compose.merge_models``
    on the named tensors between them, then the reshape of [B*N, F, 5] to [B, N, F, 5]."""
    import onnx
    from onnx import TensorProto, compose, helper

    x = example_inputs(12, spec=spec_of(model))
    with torch.no_grad():
        features, tail = _SceneStage(model)(*x)
    scene_axes = {name: {0: "scenes", 1: "vehicles"} for name in INPUT_NAMES}
    flat = {name: {0: "scene_vehicles"} for name in STAGE_OUTPUTS + [VEHICLE_OUTPUT]}
    scene = _trace_onnx(_SceneStage(model), x, INPUT_NAMES, STAGE_OUTPUTS, {**scene_axes, **flat}, opset)
    vehicle = _trace_onnx(MethodModule(model, "vehicle_stage"), (features, tail), STAGE_OUTPUTS, [VEHICLE_OUTPUT],
                          flat, opset)
    joined = compose.merge_models(_prefix_internal(scene, "scene"), _prefix_internal(vehicle, "vehicle"),
                                  io_map=[(n, n) for n in STAGE_OUTPUTS])
    g = joined.graph
    fut = model.cfg.fut_steps
    g.initializer.append(helper.make_tensor("unflatten/tail_dims", TensorProto.INT64, [2], [fut, 5]))
    g.node.extend([
        helper.make_node("Shape", ["hist"], ["unflatten/scene_dims"], start=0, end=2, name="unflatten/Shape"),
        helper.make_node("Concat", ["unflatten/scene_dims", "unflatten/tail_dims"], ["unflatten/dims"], axis=0,
                         name="unflatten/Concat"),
        helper.make_node("Reshape", [VEHICLE_OUTPUT, "unflatten/dims"], ["params"], name="unflatten/Reshape"),
    ])
    del g.output[:]
    g.output.append(helper.make_tensor_value_info("params", TensorProto.FLOAT, ["scenes", "vehicles", fut, 5]))
    if tilt_of(model) is not None:
        _append_tilt(g, model, x, opset)
    helper.set_model_props(joined, {STAGED_KEY: f"{','.join(STAGE_OUTPUTS)}->{VEHICLE_OUTPUT}"})
    _one_opset_per_domain(joined)
    onnx.checker.check_model(joined)
    return joined


UNTILTED = "params/untilted"  # a tilted model's graph: the reshaped stage output before the jitter tilt


class _TiltStage(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.tilt = model.jitter_tilt

    def forward(self, hist, hist_mask, params):
        return self.tilt(params, hist, hist_mask)


def _append_tilt(g, model, x, opset: int) -> None:
    """The jitter tilt (``models.common.JitterTilt``) as the graph's last nodes, traced on its own and spliced
    in after the reshape: so the file's ``params`` are the calibrated model's for any ONNX consumer. The cut
    into stages (``OnnxPredictor(workers=k)``) ends before it; the predictor applies it from ``TILT_KEY``."""
    with torch.no_grad():
        params = model(*x)
    axes = {"hist": {0: "scenes", 1: "vehicles"}, "hist_mask": {0: "scenes", 1: "vehicles"},
            UNTILTED: {0: "scenes", 1: "vehicles"}, "params": {0: "scenes", 1: "vehicles"}}
    traced = _trace_onnx(_TiltStage(model), (x[0], x[1], params), ["hist", "hist_mask", UNTILTED], ["params"],
                         axes, opset)
    t = _prefix_internal(traced, "tilt")
    for n in g.node:
        n.output[:] = [UNTILTED if o == "params" else o for o in n.output]
    g.node.extend(t.graph.node)
    g.initializer.extend(t.graph.initializer)
    g.value_info.extend(t.graph.value_info)


def _one_opset_per_domain(proto) -> None:
    """merge_models keeps both stages' opset imports, so the default domain is listed twice ('' and
    'ai.onnx', or '' twice); onnxruntime runs that, but its quantization tools refuse it. Keep one entry per
    domain, at the highest version listed."""
    from onnx import helper

    best: dict[str, int] = {}
    for op in proto.opset_import:
        d = "" if op.domain in ("", "ai.onnx") else op.domain
        best[d] = max(best.get(d, 0), op.version)
    del proto.opset_import[:]
    proto.opset_import.extend(helper.make_opsetid(d, v) for d, v in sorted(best.items()))


def _prefix_internal(proto, prefix: str):
    """Prefix every tensor and node name of a graph except its inputs and outputs (the two traced stages
    both have names like '/Mul_output_0'; merging needs them distinct, the joining names unchanged)."""
    g = proto.graph
    boundary = {v.name for v in g.input} | {v.name for v in g.output}
    produced = {o for n in g.node for o in n.output} | {i.name for i in g.initializer}

    def named(k):
        return prefix + (k if k.startswith("/") else "/" + k)

    rename = {k: named(k) for k in produced - boundary if k}
    for n in g.node:
        n.name = named(n.name)
        n.input[:] = [rename.get(i, i) for i in n.input]
        n.output[:] = [rename.get(o, o) for o in n.output]
    for init in g.initializer:
        init.name = rename.get(init.name, init.name)
    for v in g.value_info:
        v.name = rename.get(v.name, v.name)
    return proto


class OnnxPredictor:
    """onnxruntime session with the predictor interface: takes torch tensors or numpy arrays, returns a
    torch tensor [B, N, F, 5].

    ``workers`` > 1 (GSTCN files): the scene stage runs as one session (``threads`` intra-op threads) and
    the per-vehicle stage (GRUs and output layer, about 40% of the time at 120 vehicles) on ``workers``
    slices of the vehicles at once, each a single-threaded session: onnxruntime's GRU kernel uses one
    thread whatever ``threads`` says. The outputs are the same as ``workers=1`` (vehicles are independent
    in that stage). ``vehicle_stage=False`` (with ``workers`` > 1) builds the scene stage only, for a caller
    that runs the per-vehicle stage itself (``deploy.fused``): ``run_scene``."""

    def __init__(self, path: str | Path, threads: int | None = None, workers: int = 1, vehicle_stage: bool = True):
        import onnx
        import onnxruntime as ort

        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such ONNX model")
        self.path, self.workers = path, int(workers)
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        meta = onnx.load(str(path), load_external_data=False).metadata_props
        props = {p.key: p.value for p in meta}
        # files exported before the spec was stored were all made for the default scenes
        self.spec = SceneSpec.from_json(props[SPEC_KEY]) if SPEC_KEY in props else DEFAULT_SPEC
        self.arch = props.get("gstcn.arch", "")
        carry_dof(self, json.loads(props[DOF_KEY]) if DOF_KEY in props else None)
        # the graph has the tilt as its last nodes; the stages it is cut into for workers > 1 do not, and the
        # online scene mode's run_vehicles neither: those apply it from the metadata
        tilt = json.loads(props[TILT_KEY]) if TILT_KEY in props else None
        self.jitter_tilt = None if tilt is None else tilt_from(tilt["slope"], tilt["log_ref"])

        def session(proto_or_path, intra, stop_spinning=False):
            so = ort.SessionOptions()
            if intra:
                so.intra_op_num_threads = intra
            if stop_spinning:
                # pool threads that spin on after Run take the cores from the vehicle-stage workers (10.0
                # instead of 7.9 ms at 120 vehicles here) and from whatever else runs in the stack
                so.add_session_config_entry("session.force_spinning_stop", "1")
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            src = proto_or_path if isinstance(proto_or_path, str) else proto_or_path.SerializeToString()
            return ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])

        if self.workers == 1:
            self.session = session(str(path), threads, stop_spinning=True)
            # a traced graph drops inputs its model never reads (V-LSTM: hist_mask); feed only the others
            self.inputs = {i.name for i in self.session.get_inputs()}
            return
        proto = onnx.load(str(path))
        if STAGED_KEY not in {p.key for p in proto.metadata_props}:
            raise ValueError(f"{path}: not a staged GSTCN export (no '{STAGED_KEY}' metadata), so it cannot "
                             f"be split across workers; re-export it with `gstcn export` or use workers=1")
        from concurrent.futures import ThreadPoolExecutor

        from onnx.utils import Extractor

        cut = Extractor(proto)
        self.scene = session(cut.extract_model(INPUT_NAMES, STAGE_OUTPUTS), threads, stop_spinning=True)
        if not vehicle_stage:
            self.vehicle = self.pool = None
            return
        # one session run from several threads at once (onnxruntime's Run is thread-safe)
        self.vehicle = session(cut.extract_model(STAGE_OUTPUTS, [VEHICLE_OUTPUT]), 1)
        self.pool = ThreadPoolExecutor(self.workers - 1, thread_name_prefix="gstcn-vehicles")

    def eval(self):
        return self

    @property
    def staged(self) -> bool:
        """Whether ``run_scene`` / ``run_vehicles`` run (the online predictor then puts each scene's centre
        alone through the per-vehicle stage)."""
        return self.workers > 1 and getattr(self, "vehicle", None) is not None

    def __call__(self, hist, hist_mask, veh_mask) -> torch.Tensor:
        feed = {"hist": np.asarray(hist, dtype=np.float32), "hist_mask": np.asarray(hist_mask, dtype=bool),
                "veh_mask": np.asarray(veh_mask, dtype=bool)}
        if feed["hist"].shape[0] == 0 or feed["hist"].shape[1] == 0:
            # onnxruntime would fail inside the graph (or abort in its GRU kernel): say so here
            raise ValueError(f"hist {feed['hist'].shape}: no scenes or no vehicles, nothing to predict")
        if self.workers == 1:  # the whole file: a tilt is in its graph (_append_tilt)
            return torch.from_numpy(self.session.run(None, {k: v for k, v in feed.items() if k in self.inputs})[0])
        if self.vehicle is None:
            raise ValueError("this predictor holds the scene stage only (vehicle_stage=False): run_scene")
        B, N = feed["hist"].shape[:2]
        out = self.run_vehicles(*self.scene.run(None, feed))
        return apply_tilt(self, torch.from_numpy(out.reshape(B, N, *out.shape[1:])), feed["hist"], feed["hist_mask"])

    def run_scene(self, hist, hist_mask, veh_mask):
        """The scene stage alone (``workers`` > 1): -> (vehicle_features, vehicle_tail) arrays."""
        if self.workers == 1:
            raise ValueError("run_scene / run_vehicles need a predictor cut into its stages (workers > 1)")
        if np.shape(hist)[0] == 0 or np.shape(hist)[1] == 0:
            raise ValueError(f"hist {np.shape(hist)}: no scenes or no vehicles, nothing to predict")
        return self.scene.run(None, {"hist": np.asarray(hist, dtype=np.float32),
                                     "hist_mask": np.asarray(hist_mask, dtype=bool),
                                     "veh_mask": np.asarray(veh_mask, dtype=bool)})

    def run_vehicles(self, features, tail) -> np.ndarray:
        """The per-vehicle stage on ``workers`` slices at once: -> params [B*N, F, 5]."""
        if self.workers == 1 or self.vehicle is None or len(features) == 0:  # (ORT's GRU aborts on a batch of 0)
            raise ValueError("run_vehicles needs a predictor cut into its stages (workers > 1) and >= 1 vehicle")
        # never an empty slice: onnxruntime's GRU aborts the process (std::terminate) on a batch of 0
        n_parts = max(1, min(self.workers, len(features)))
        cuts = np.linspace(0, len(features), n_parts + 1).round().astype(int)

        def run(k):
            lo, hi = cuts[k], cuts[k + 1]
            return self.vehicle.run(None, {STAGE_OUTPUTS[0]: features[lo:hi], STAGE_OUTPUTS[1]: tail[lo:hi]})[0]

        pending = [self.pool.submit(run, k) for k in range(1, n_parts)]
        return np.concatenate([run(0)] + [f.result() for f in pending])  # this thread takes the first slice


def export_torchscript(model, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dof = _dof_json(model)  # first: a model whose dof come per vehicle is refused before the trace
    traced = trace(model)
    tmp = path.with_name(f".{path.name}.tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # TorchScript is deprecated but still the
        torch.jit.save(traced, str(tmp),                      # format C++ stacks load without Python
                       _extra_files={SPEC_FILE: spec_of(model).to_json(), DOF_FILE: dof})
    tmp.replace(path)
    return path


class TracedPredictor(torch.nn.Module):
    """A traced model (TorchScript) with the scene spec it was made for as ``.spec``."""

    def __init__(self, traced, spec: SceneSpec):
        super().__init__()
        self.traced, self.spec = traced, spec

    def forward(self, hist, hist_mask, veh_mask):
        return self.traced(hist, hist_mask, veh_mask)


def trace(model):
    dev = next(model.parameters()).device  # example inputs where the model is (a GPU model traces on GPU)
    spec = spec_of(model)
    x = tuple(t.to(dev) for t in example_inputs(12, 2, spec))
    check = tuple(t.to(dev) for t in example_inputs(31, 1, spec, seed=1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # traced on one shape; shapes are read at run time (no Python branches depend on them), and
        # check_inputs verifies a second shape traces to the same graph
        return torch.jit.trace(model.eval(), x, check_inputs=[check])


def available(backend: str) -> tuple[bool, str]:
    """(can this machine run ``backend``, why not): reduced precision needs the CPU's instructions."""
    import importlib.util

    if backend == "eager-bf16" and not ({"avx512_bf16", "amx_bf16"} & cpu_flags()):
        return False, "the CPU has no bf16 instructions (avx512_bf16 / amx_bf16)"
    if backend.startswith("onnx"):
        missing = [m for m in ("onnx", "onnxruntime") if importlib.util.find_spec(m) is None]
        if missing:
            return False, f"install the export extra (pip install 'gstcn[export]'): {missing} missing"
    if backend in FUSED_TDE:
        from .fused import AMX_FLAGS, compiler_available

        ok, why = compiler_available()
        if not ok:
            return False, why
        if backend == "fused-amx" and not AMX_FLAGS <= cpu_flags():
            return False, f"the CPU has no AMX bf16 tile unit ({', '.join(sorted(AMX_FLAGS))})"
    if backend == "onnx-int8" and importlib.util.find_spec("ml_dtypes") is None:
        return False, "onnxruntime's quantization tools need ml_dtypes (in the export extra)"
    return True, ""


class Bf16Predictor(torch.nn.Module):
    """The eager model under CPU autocast to bfloat16: convolutions, matrix products and the GRUs take
    bf16 operands (fp32 accumulation); the output layer and the mapping to positions stay fp32, so the
    means are not rounded to bf16's 8 bits (0.4 m at 100 m)."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    @property
    def jitter_tilt(self):
        return getattr(self.model, "jitter_tilt", None)

    def scene_stage(self, hist, hist_mask, veh_mask):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return self.model.scene_stage(hist, hist_mask, veh_mask)

    def centre_stage(self, hist, hist_mask, veh_mask, centre):
        """The model's ``centre_stage`` (the online scene mode's TDE window) under the same autocast."""
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return self.model.centre_stage(hist, hist_mask, veh_mask, centre)

    def tail(self, hist, hist_mask, veh_mask):
        return self.model.tail(hist, hist_mask, veh_mask)

    def vehicle_stage(self, seq, tail):
        from ..models.gstcn import to_params

        m = self.model
        if m.cfg.use_gru:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                enc, h = m.encoder(seq)
                seq, _ = m.decoder(enc, h)
        out = m.head(seq.float())
        return to_params(out.unsqueeze(0), tail.unsqueeze(0), m.cfg.output, m.cfg.pos_scale)[0]

    def forward(self, hist, hist_mask, veh_mask):
        B, N = hist.shape[:2]
        p = self.vehicle_stage(self.scene_stage(hist, hist_mask, veh_mask), self.tail(hist, hist_mask, veh_mask))
        return apply_tilt(self, p.reshape(B, N, *p.shape[1:]), hist, hist_mask)


def quantize_onnx(fp32_path: str | Path, out_path: str | Path, calibration) -> Path:
    """Static int8 quantization (QDQ: QuantizeLinear / DequantizeLinear around the convolutions and matrix
    products, weights per channel) with onnxruntime's tools, activation ranges calibrated on
    ``calibration``: an iterable of (hist, hist_mask, veh_mask) batches, real prepared scenes where the
    caller has them. The GRUs stay float (onnxruntime has no static int8 GRU)."""
    import onnx
    from onnx import helper
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter([{"hist": np.asarray(h, np.float32), "hist_mask": np.asarray(hm, bool),
                             "veh_mask": np.asarray(vm, bool)} for h, hm, vm in calibration])

        def get_next(self):
            return next(self.it, None)

    out_path = Path(out_path)
    tmp = out_path.with_name(f".{out_path.name}.tmp")
    try:
        quantize_static(str(fp32_path), str(tmp), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                        op_types_to_quantize=["Conv", "MatMul", "Gemm"])
        src, q = onnx.load(str(fp32_path), load_external_data=False), onnx.load(str(tmp))
        helper.set_model_props(q, {p.key: p.value for p in src.metadata_props})  # spec and stage markers
        onnx.save(q, str(tmp))
        tmp.replace(out_path)
    finally:
        tmp.unlink(missing_ok=True)
    return out_path


def optimize(model, backend: str = "eager", onnx_path: str | Path | None = None, threads: int | None = None,
             calibration=None):
    """A predictor for ``backend`` built from a trained (eval-mode) model. ``onnx-int8`` calibrates on
    ``calibration`` ((hist, hist_mask, veh_mask) batches; synthetic scenes of 10-120 vehicles if None).
    ``onnx-fused`` (``deploy.fused``) keeps its small TDE graph in memory and ``fused`` has none, so
    ``onnx_path`` does not apply to them."""
    model = model.eval()
    # a model whose dof come per vehicle runs eagerly only: refused before the backend's availability, which
    # would send its user to a machine that has the backend only to be refused there
    dof = fixed_dof(model) if backend != "eager" else None
    ok, why = available(backend) if backend in BACKENDS else (True, "")
    if not ok:
        raise RuntimeError(f"backend {backend} is not available here: {why}")
    if backend == "eager":
        return model
    return carry_dof(_optimized(model, backend, onnx_path, threads, calibration), dof)


def _optimized(model, backend: str, onnx_path, threads, calibration):
    """``optimize``'s predictor for a backend other than eager."""
    if backend == "eager-bf16":
        if not hasattr(model, "scene_stage"):
            raise ValueError("eager-bf16 is a GSTCN path (scene and vehicle stages)")
        if has_maneuvers(model):
            raise ValueError("eager-bf16 runs the plain GRU decoder: not a model with maneuvers (--maneuvers)")
        return Bf16Predictor(model).eval()
    if backend == "onnx-int8":
        if has_maneuvers(model):
            raise ValueError("onnx-int8 quantizes the maneuver heads ahead of their argmax, which can switch a "
                             "vehicle's maneuver and its whole trajectory: not a model with maneuvers")
        if calibration is None:
            calibration = [example_inputs(n, 1, spec_of(model), seed=n) for n in (10, 30, 60, 90, 120)]
        out = Path(onnx_path) if onnx_path else Path(tempfile.mkdtemp(prefix="gstcn-onnx-")) / "model-int8.onnx"
        with tempfile.TemporaryDirectory(prefix="gstcn-fp32-") as d:  # the fp32 file only feeds the quantizer
            quantize_onnx(export_onnx(model, Path(d) / "model-fp32.onnx"), out, calibration)
        return OnnxPredictor(out, threads)
    if backend == "torchscript":
        return TracedPredictor(trace(model), spec_of(model))
    if backend == "compile":
        return torch.compile(model, dynamic=False)
    if backend in FUSED_TDE:
        from .fused import FusedPredictor, supports, supports_amx, supports_tde

        ok, why = (supports if backend == "onnx-fused" else supports_amx if backend == "fused-amx"
                   else supports_tde)(model)
        if not ok:
            raise ValueError(why)
        return FusedPredictor(model, threads, tde=FUSED_TDE[backend])
    if backend in ("onnx", "onnx-parallel"):
        if onnx_path is None:
            onnx_path = Path(tempfile.mkdtemp(prefix="gstcn-onnx-")) / "model.onnx"
        workers = (threads or torch.get_num_threads()) if backend == "onnx-parallel" else 1
        return OnnxPredictor(export_onnx(model, onnx_path), threads, workers)
    raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")


def max_mean_difference(reference, other, sizes=(1, 12, 60, 120), batch: int = 2, seed: int = 0) -> float:
    """Largest |mu_other - mu_reference| (m) over scenes of the given sizes."""
    return max_differences(reference, other, sizes, batch, seed)[0]


@torch.no_grad()
def max_differences(reference, other, sizes=(1, 12, 60, 120), batch: int = 2, seed: int = 0) -> tuple[float, float]:
    """(largest |mu_other - mu_reference| (m), largest |sigma_other / sigma_reference - 1|) over scenes of the
    given sizes: the sigmas too, so that a path that lost a calibration of them (the jitter tilt) shows."""
    worst_mu = worst_sigma = 0.0
    spec = spec_of(reference)
    for k, n in enumerate(sizes):
        x = example_inputs(n, batch, spec, seed=seed + k)
        a, b = reference(*x).double(), other(*x).double()
        worst_mu = max(worst_mu, float((a[..., :2] - b[..., :2]).abs().max()))
        worst_sigma = max(worst_sigma, float((b[..., 2:4] / a[..., 2:4] - 1).abs().max()))
    return worst_mu, worst_sigma


def load_torchscript(path: str | Path):
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such TorchScript file")
    extra = {SPEC_FILE: "", DOF_FILE: ""}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = torch.jit.load(str(path), _extra_files=extra).eval()
    pred = TracedPredictor(traced, SceneSpec.from_json(extra[SPEC_FILE]) if extra[SPEC_FILE] else DEFAULT_SPEC).eval()
    return carry_dof(pred, json.loads(extra[DOF_FILE]) if extra[DOF_FILE] else None)
