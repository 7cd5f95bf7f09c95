"""Checkpoint -> ONNX landmark model with its metadata.

    python -m training.export --checkpoint C.pt --out M.onnx [--opset 17] [--card MODEL_CARD.md]
                              [--quantize {none,dynamic,static}]

The graph (opset >= 17, dynamic batch) contains the whole network side of the solver: the two
views flattened into the batch, the UNet, the spatial softmax, centre of mass and fusion.

    input   depth            (B, 2, R, R) float32  normalized depth maps, views in
                                                   ``core.render.VIEW_NAMES`` order ("xy", "yz")
    output  landmarks_norm   (B, L, 3)    float32  landmarks in the normalized cube
            sigma_norm       (B, L, 3)    float32  heatmap spread per axis (a sigma estimate)

Denormalization stays outside the graph, in numpy at run time
(``core.render.NormalizationParams.invert``: world = (n - 0.5) * scale + centre; a sigma scales by
``scale``), because the normalization is computed from the raw cloud by the same numpy code before
the graph runs. ``core.infer.LandmarkModel`` does all of it.

Metadata (``metadata_props``, every value a string, JSON where structured): see ``METADATA_KEYS``.
"""

from __future__ import annotations

import argparse
import io
import json
import platform
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

from noisetail_addon import __version__
from noisetail_addon.core import render
from training.models import ExportWrapper, LandmarkNet, ModelSpec, PointConfig, PointExportWrapper, build_model, gflops

MODEL_FORMAT = "noisetail-landmarks-1"
DEFAULT_OPSET = 17
INPUT_NAME = "depth"
OUTPUT_NAMES = ("landmarks_norm", "sigma_norm")
# The point-attention family's graph: the normalized cloud and its mask in, the landmarks, their
# spreads and each landmark's assignment over the points (last column: no point) out.
POINT_INPUT_NAMES = ("points", "mask")
POINT_OUTPUT_NAMES = ("landmarks_norm", "sigma_norm", "assignment")
EXAMPLE_POINTS = 48  # the traced example's point count (the exported axis is dynamic)
METADATA_KEYS = (
    "noisetail.format",           # MODEL_FORMAT
    "noisetail.version",          # NoiseTail version that exported it
    "noisetail.layout",           # layout name (core.layouts)
    "noisetail.landmark_labels",  # JSON list: markers then joints
    "noisetail.num_markers",      # landmarks [0, num_markers) are markers
    "noisetail.resolution",       # R
    "noisetail.render",           # JSON: resolution, splat_radius (px) of core.render.RenderConfig
    "noisetail.normalization",    # JSON: the core.render.normalize constants and view axes
    "noisetail.model",            # JSON: UNetConfig
    "noisetail.training",         # JSON: training data, config, epochs, wall time, machine, metrics
    "noisetail.io",               # JSON: input/output names and units
    "noisetail.input",            # "depth" (UNet) or "points" (point attention; absent = depth)
)


def normalization_constants() -> dict:
    """The input contract a model was trained with (checked by ``core.infer`` at load time)."""
    return {"fill": render.FILL, "robust_quantile": render.ROBUST_QUANTILE, "outlier_gate_m": render.OUTLIER_GATE,
            "min_scale_m": render.MIN_SCALE, "cube_centre": render.CUBE_CENTRE, "median": render.MEDIAN,
            "view_names": list(render.VIEW_NAMES), "view_axes": [[list(a) for a in v] for v in render.VIEW_AXES],
            "empty_depth": render.EMPTY_DEPTH, "pixel_centre": render.PIXEL_CENTRE}


def build_metadata(spec: ModelSpec, training: dict | None = None, render_config: render.RenderConfig | None = None
                   ) -> dict[str, str]:
    points = isinstance(spec.config, PointConfig)
    if points:  # no views: the normalized cloud is the input (core.render.normalized_cloud)
        rc_doc = {"resolution": 0, "splat_radius": 0.0}
        io_doc = {"input": {POINT_INPUT_NAMES[0]: "(B, N, 3) float32 normalized cloud, 0 where masked",
                            POINT_INPUT_NAMES[1]: "(B, N) float32, 1 = a real point"},
                  "outputs": {POINT_OUTPUT_NAMES[0]: "(B, L, 3) normalized cube coordinates",
                              POINT_OUTPUT_NAMES[1]: "(B, L, 3) assignment spread per axis, normalized units",
                              POINT_OUTPUT_NAMES[2]: "(B, L, N + 1) soft assignment of each landmark over the "
                                                     "points; the last column: no point"}}
    else:
        rc = render_config or render.RenderConfig(resolution=spec.config.resolution)
        if rc.resolution != spec.config.resolution:
            raise ValueError(f"render resolution {rc.resolution} != model resolution {spec.config.resolution}")
        rc_doc = {"resolution": rc.resolution, "splat_radius": rc.radius}
        io_doc = {"input": {INPUT_NAME: "(B, 2, R, R) float32 normalized depth, views " + ",".join(render.VIEW_NAMES)},
                  "outputs": {OUTPUT_NAMES[0]: "(B, L, 3) normalized cube coordinates",
                              OUTPUT_NAMES[1]: "(B, L, 3) heatmap standard deviation per axis, normalized units"}}
    io_doc["denormalize"] = "world = (landmarks_norm - cube_centre) * scale + centre; sigma_world = sigma_norm * scale"
    io_doc["gflop"] = round(gflops(spec.config, spec.num_landmarks), 4)
    return {
        "noisetail.format": MODEL_FORMAT,
        "noisetail.version": __version__,
        "noisetail.layout": spec.layout,
        "noisetail.landmark_labels": json.dumps(list(spec.landmark_labels)),
        "noisetail.num_markers": str(int(spec.num_markers)),
        "noisetail.resolution": str(int(rc_doc["resolution"])),
        "noisetail.render": json.dumps(rc_doc),
        "noisetail.normalization": json.dumps(normalization_constants()),
        "noisetail.model": json.dumps(spec.config.to_dict()),
        "noisetail.training": json.dumps(training or {}),
        "noisetail.io": json.dumps(io_doc),
        "noisetail.input": "points" if points else "depth",
    }


def onnx_bytes(net, opset: int = DEFAULT_OPSET, batch: int = 1) -> bytes:
    """The traced graph (TorchScript exporter: torch 2.13's dynamo exporter needs onnxscript, and
    this graph has no control flow), batch dimension (and a point model's point count) dynamic."""
    if isinstance(net.config, PointConfig):
        wrapper = PointExportWrapper(net).eval()
        example = (torch.rand(batch, EXAMPLE_POINTS, 3), torch.ones(batch, EXAMPLE_POINTS))
        names, outputs = list(POINT_INPUT_NAMES), list(POINT_OUTPUT_NAMES)
        axes = {names[0]: {0: "batch", 1: "points"}, names[1]: {0: "batch", 1: "points"},
                outputs[0]: {0: "batch"}, outputs[1]: {0: "batch"}, outputs[2]: {0: "batch", 2: "slots"}}
    else:
        wrapper = ExportWrapper(net).eval()
        res = net.config.resolution
        example = (torch.zeros(batch, render.NUM_VIEWS, res, res),)
        names, outputs = [INPUT_NAME], list(OUTPUT_NAMES)
        axes = {INPUT_NAME: {0: "batch"}, OUTPUT_NAMES[0]: {0: "batch"}, OUTPUT_NAMES[1]: {0: "batch"}}
    buffer = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the legacy-exporter deprecation notice, tracer warnings
        torch.onnx.export(wrapper, example, buffer, dynamo=False, opset_version=opset, input_names=names,
                          output_names=outputs, do_constant_folding=True, dynamic_axes=axes)
    return buffer.getvalue()


def with_metadata(model_bytes: bytes, metadata: dict[str, str]) -> bytes:
    import onnx

    model = onnx.load_from_string(model_bytes)
    del model.metadata_props[:]
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, str(value)
    model.producer_name = "noisetail"
    model.producer_version = __version__
    model.doc_string = __doc__.split("\n\n")[2].strip() if __doc__ else ""
    onnx.checker.check_model(model)
    return model.SerializeToString()


def export_model(net: LandmarkNet, out: str | Path, training: dict | None = None, opset: int = DEFAULT_OPSET,
                 render_config: render.RenderConfig | None = None) -> Path:
    if opset < 17:
        raise ValueError("opset >= 17 required")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    was_training = net.training
    net.eval()
    try:
        data = with_metadata(onnx_bytes(net, opset), build_metadata(net.spec, training, render_config))
    finally:
        net.train(was_training)
    out.write_bytes(data)
    return out


def quantize(src: str | Path, dst: str | Path, mode: str = "dynamic", calibration: np.ndarray | None = None) -> Path:
    """int8 copies of an exported model (ONNX Runtime quantization; metadata kept).

    ``dynamic``: int8 weights, activations quantized at run time. ``static``: QDQ int8 weights and
    activations with ranges from ``calibration`` depth maps (N, 2, R, R)."""
    import onnx
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_dynamic, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    src, dst = Path(src), Path(dst)
    pre = dst.with_suffix(".pre.onnx")
    quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
    try:
        if mode == "dynamic":
            quantize_dynamic(str(pre), str(dst), weight_type=QuantType.QInt8)
        elif mode == "static":
            if calibration is None:
                raise ValueError("static quantization needs calibration depth maps")
            quantize_static(str(pre), str(dst), _CalibrationReader(calibration), quant_format=QuantFormat.QDQ,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True,
                            # keep the softmax/centre-of-mass tail in float: it is where the sub-pixel accuracy is
                            nodes_to_exclude=_tail_nodes(pre))
        else:
            raise ValueError(f"unknown quantization mode '{mode}'")
    finally:
        pre.unlink(missing_ok=True)
    original, quantized = onnx.load(str(src)), onnx.load(str(dst))
    del quantized.metadata_props[:]
    for entry in original.metadata_props:
        quantized.metadata_props.add(key=entry.key, value=entry.value)
    quantized.metadata_props.add(key="noisetail.quantization", value=mode)
    onnx.save(quantized, str(dst))
    return dst


def _tail_nodes(path: Path) -> list[str]:
    """Names of every node after the last convolution (softmax, centre of mass, fusion)."""
    import onnx

    nodes = list(onnx.load(str(path)).graph.node)
    last_conv = max(i for i, n in enumerate(nodes) if n.op_type == "Conv")
    return [n.name for n in nodes[last_conv + 1:]]


class _CalibrationReader:
    def __init__(self, depth: np.ndarray, batch: int = 8):
        self.batches = [depth[i:i + batch].astype(np.float32) for i in range(0, len(depth), batch)]
        self.index = 0

    def get_next(self):
        if self.index >= len(self.batches):
            return None
        self.index += 1
        return {INPUT_NAME: self.batches[self.index - 1]}

    def rewind(self):
        self.index = 0


def machine_description() -> str:
    import os

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return f"{cpu}, {os.cpu_count()} CPU threads, {gpu}, torch {torch.__version__}"


def load_checkpoint_model(path: str | Path, use_best: bool = True) -> tuple[LandmarkNet, dict]:
    """A checkpoint written by ``training.train`` -> (network in eval mode, checkpoint dict)."""
    ckpt = torch.load(str(path), map_location="cpu", weights_only=False)
    spec = ModelSpec.from_dict(ckpt["model_spec"])
    net = build_model(spec)
    net.load_state_dict(ckpt["model"])
    return net.eval(), ckpt


def training_summary(ckpt: dict, warm_started_from: list[tuple[str, dict]] | None = None) -> dict:
    """The "noisetail.training" metadata from a checkpoint's record. ``warm_started_from``: the
    (path, checkpoint) stages this run's weights started from (``training.ablate --init``),
    earliest first, each started from the one before it; the card counts what the weights saw
    before as well."""
    record = dict(ckpt.get("summary", {}))
    record.setdefault("config", ckpt.get("config", {}).get("name"))
    record.setdefault("samples_seen", int(ckpt.get("samples_seen", 0)))
    record.setdefault("exported_step", ckpt.get("step"))
    source = ckpt.get("config", {}).get("source", {})
    record.setdefault("calibration_share", source.get("calibration_share", 0.0))
    record.setdefault("source_kind", source.get("kind", "synth"))
    placement = source.get("synth", {}).get("placement") or {}
    if placement.get("prob", 0) > 0:
        record.setdefault("placement", placement)
    if record["source_kind"] == "balanced":
        record.setdefault("balance", {k: source.get("balance", {}).get(k) for k in ("weights", "oversample_share", "method")})
    if warm_started_from:
        stages = warm_started_from
        befores = [training_summary(stage) for _, stage in stages]
        total = lambda key: (sum(b[key] for b in befores)  # noqa: E731
                             if all(isinstance(b.get(key), (int, float)) for b in befores) else None)
        last = befores[-1]
        record["warm_start"] = {"checkpoint": stages[-1][0], "config": last.get("config"),
                                "samples_seen": total("samples_seen"), "cpu_time_s": total("cpu_time_s"),
                                "wall_time_s": total("wall_time_s"), "corpus": last.get("corpus"),
                                "stages": [{"checkpoint": path, "config": b.get("config"),
                                            "samples_seen": b.get("samples_seen"), "cpu_time_s": b.get("cpu_time_s")}
                                           for (path, _), b in zip(stages, befores)]}
    return record


def selection_text(summary: dict) -> str:
    """Which checkpoint was exported: the best validation one, or the budget's end."""
    best = summary.get("best", {}) or {}
    rule = f"best validation rmse3 = (1 - PCK3) x RMSE on `{summary.get('val_set')}`"
    if summary.get("exported_step") is None or best.get("step") == summary.get("exported_step"):
        return f"{rule}, at step {best.get('step')}"
    return (f"the last checkpoint (step {summary['exported_step']}, the budget's end; the {rule} "
            f"was at step {best.get('step')})")


def config_text(name: str | None) -> str:
    """The card's training config: a file of ``training/configs``, or a ``training.ablate`` run
    (its base config + a ``balanced_<run>`` file)."""
    from training.ablate import CONFIG_PREFIX, variant_of_run_name
    from training.configs import CONFIG_DIR

    if name and (CONFIG_DIR / f"{name}.json").exists():
        return f"`{name}` (`training/configs`)"
    run = variant_of_run_name(name)
    if run is not None:
        return f"`{name}` (`training.ablate`: the base config + `training/configs/{CONFIG_PREFIX}{run}.json`)"
    return f"`{name}`"


def balance_text(balance: dict | None) -> str:
    """The synthesis row's note on relevance balancing (``training/balance``), if the run used it."""
    if not balance:
        return ""
    parts = []
    if balance.get("weights"):
        parts.append("relevance weights ρ (RVPoser reconstruction error) on the loss")
    if balance.get("oversample_share"):
        parts.append(f"{balance.get('method')} oversampling of tail poses as "
                     f"{100 * balance['oversample_share']:.0f} % of every batch")
    return ("; balanced regression: " + ", ".join(parts)) if parts else "; balanced source without weights or oversampling"


def placement_text(placement: dict | None) -> str:
    """The synthesis row's note on wide per-subject marker placement (``training/synth/placement.py``)."""
    if not placement:
        return ""
    from training.synth.config import PlacementConfig

    cfg = PlacementConfig(**{k: v for k, v in placement.items() if k in PlacementConfig.__dataclass_fields__})
    moved = "/".join(entry[0] for entry in cfg.along_segment)
    text = (f"; wide per-subject marker placement in {100 * cfg.prob:.0f} % of samples: every marker slid in the "
            f"skin's tangent plane (N(0, {100 * cfg.skin_offset_sigma:.1f} cm) per axis, at most "
            f"{100 * cfg.skin_offset_max:.0f} cm, independently per side), {moved} at a fraction "
            f"U({cfg.along_range[0]:g}, {cfg.along_range[1]:g}) of their segment drawn per side")
    if cfg.missing_prob:
        text += f", each missing from the input with p = {cfg.missing_prob:g}"
    return text


def real_takes_section(real_takes: dict | None) -> str:
    """The card's section on real takes (``training.evaluate --real-takes --json``), or empty."""
    if not real_takes:
        return ""
    from training.evaluate import real_takes_table

    radius = next(iter(real_takes.values())).get("radius_mm")
    return ("## Real takes (the network alone)\n\n"
            "Labels stripped and each frame's points shuffled, no tracking (`python -m training.evaluate "
            "--model M.onnx --real-takes`). Per limb: the share of frames in which every recorded marker of the "
            f"limb lands on its own recorded point (nearest within {radius:.0f} mm); swap rates: the share of frames in "
            "which most of a limb pair's markers land on the other side's limb, or most of the torso's markers on "
            "their mirror (mirrored) or half-turn (seen from behind) partner "
            "(`noisetail_addon/core/infer/real_check.py`).\n\n"
            f"{real_takes_table(real_takes)}\n\n")


def warm_start_row(summary: dict) -> str:
    warm = summary.get("warm_start")
    if not warm:
        return ""
    cpu, samples = warm.get("cpu_time_s"), warm.get("samples_seen") or 0
    cpu_text = f", {cpu / 60:.0f} CPU-minutes" if isinstance(cpu, (int, float)) else ""
    stages = warm.get("stages") or []
    if len(stages) > 1:
        cpu_text += " over " + ", then ".join(
            f"`{st.get('checkpoint')}` ({st.get('samples_seen')} samples"
            + (f", {st['cpu_time_s'] / 60:.0f} CPU-minutes" if isinstance(st.get("cpu_time_s"), (int, float)) else "")
            + ")" for st in stages)
    total_cpu = (f"{(cpu + summary['cpu_time_s']) / 60:.0f} CPU-minutes, "
                 if isinstance(cpu, (int, float)) and isinstance(summary.get("cpu_time_s"), (int, float)) else "")
    return (f"\n| warm start | the weights of `{warm.get('checkpoint')}` (config `{warm.get('config')}`: {samples} samples"
            f"{cpu_text}); the rows above count this run only; in all: {total_cpu}"
            f"{samples + int(summary.get('samples_seen') or 0)} samples |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.export", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="checkpoint from training.train (best.pt or last.pt)")
    parser.add_argument("--out", required=True, help="output .onnx")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET)
    parser.add_argument("--card", default=None, help="also write a model card (Markdown) here")
    parser.add_argument("--eval-json", action="append", default=[],
                        help="training.evaluate report(s) to put in the card (one per noise preset)")
    parser.add_argument("--bench-json", default=None, help="noisetail_addon bench report for the card")
    parser.add_argument("--real-json", action="append", default=[],
                        help="training.evaluate --real-takes report(s) for the card (the network alone on real takes)")
    parser.add_argument("--no-check", action="store_true", help="skip the torch vs ONNX Runtime parity check")
    parser.add_argument("--warm-started-from", action="append", default=[], metavar="CKPT",
                        help="the checkpoint this run's weights started from (training.ablate --init), for the "
                             "card; repeat for a chain of warm starts, earliest first")
    args = parser.parse_args(argv)
    net, ckpt = load_checkpoint_model(args.checkpoint)
    before = [(path, torch.load(path, map_location="cpu", weights_only=False)) for path in args.warm_started_from]
    summary = training_summary(ckpt, before)
    out = export_model(net, args.out, training=summary, opset=args.opset)
    if not args.no_check:
        error = parity_error(net, out)
        print(f"torch vs ONNX Runtime: max |diff| {error:.2e} (normalized units)")
        if error > 1e-4:
            print("error: parity check failed", file=sys.stderr)
            return 1
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    if args.card:
        evals = [json.loads(Path(p).read_text()) for p in args.eval_json]
        bench = json.loads(Path(args.bench_json).read_text()) if args.bench_json else None
        real = {}
        for path in args.real_json:
            real.update(json.loads(Path(path).read_text())["real_takes"])
        write_model_card(args.card, net.spec, summary, model_file=out.name, evaluations=evals, bench=bench,
                         opset=args.opset, real_takes=real)
        print(f"wrote {args.card}")
    return 0


CARD_TEMPLATE = Path(__file__).resolve().parents[1] / "noisetail_addon" / "assets" / "models" / "MODEL_CARD_TEMPLATE.md"


def _metrics_table(evaluations: list[dict]) -> str:
    if not evaluations:
        return "(not evaluated yet: run `python -m training.evaluate --model M.onnx --bench DIR --json E.json` per noise " \
               "preset and pass `--eval-json E.json` to the export)"
    rows = ["| benchmark | preset | frames | group | RMSE mm | JPE mm | PCK1 % | PCK3 % | PCK7 % | rmse3 |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for ev in evaluations:
        for group in ("markers", "joints", "all"):
            if group in ev:
                m = ev[group]
                rows.append(f"| {Path(ev.get('bench', '')).name} | {ev.get('preset')} | {ev.get('frames')} | {group} | "
                            f"{m['rmse_mm']:.1f} | {m['jpe_mm']:.1f} | {100 * m['pck1']:.1f} | {100 * m['pck3']:.1f} | "
                            f"{100 * m['pck7']:.1f} | {m['rmse3']:.1f} |")
    return "\n".join(rows)


def architecture_description(cfg) -> dict:
    """The model card's method, architecture and input/output rows for a config of either family."""
    if isinstance(cfg, PointConfig):
        return {
            "method": ("Point attention (NoiseTail's second family beside the paper's UNet, \"Noise-in, Bias-out\", "
                       "Albanis et al. 2023): each point of the normalized cloud a token, self-attention over the "
                       "points, one learned query per landmark, and per landmark a soft assignment over the points "
                       "(plus a no-point slot) and an offset: landmark = attention-weighted mean of the points + offset."),
            "architecture": (f"point attention, width {cfg.width}, {cfg.heads} heads, {cfg.encoder_layers} encoder + "
                             f"{cfg.decoder_layers} decoder blocks, Fourier features of {cfg.fourier} octaves"),
            "input_doc": "`points` (B, N, 3) normalized cloud and `mask` (B, N) (`core.render.normalized_cloud`), "
                         "any N",
            "outputs_doc": "`landmarks_norm`, `sigma_norm` (B, L, 3), normalized; `assignment` (B, L, N + 1); "
                           "world = (n - 0.5) * scale + centre",
            "render_note": "", "spread_name": "assignment",
        }
    return {
        "method": ("Method: \"Noise-in, Bias-out: Balanced and Real-time MoCap Solving\" (Albanis et al. 2023): two "
                   "orthographic depth views, a UNet predicting one heatmap per landmark and view, spatial softmax, "
                   "centre of mass, marginal fusion of the views."),
        "architecture": (f"UNet, {cfg.resolution} x {cfg.resolution} input, widths {'-'.join(map(str, cfg.widths))}, "
                         f"decoder {'-'.join(map(str, cfg.decoder))} ({cfg.decoder_convs} conv/block), "
                         f"norm order {cfg.norm_order}"),
        "input_doc": "`depth` (B, 2, R, R): views xy and yz of the normalized cloud (`noisetail_addon/core/render`)",
        "outputs_doc": "`landmarks_norm`, `sigma_norm` (B, L, 3), normalized; world = (n - 0.5) * scale + centre",
        "render_note": ", rendering", "spread_name": "heatmap",
    }


def corpus_sources(corpus) -> dict:
    """The per-source table ({source: {files, passed, usable_minutes, ...}}) of a prepared corpus'
    ``report.json``; empty when there is no corpus or no readable report."""
    if not corpus:
        return {}
    try:
        return json.loads((Path(corpus) / "report.json").read_text()).get("sources", {})
    except (OSError, TypeError, ValueError):
        return {}


def corpus_minutes(corpus) -> str:
    """"34.2 min CMU + 10.6 min bvh-extra/accad_female1 + ..." from a prepared corpus' report."""
    sources = corpus_sources(corpus)
    parts = [f"{v['usable_minutes']:.1f} min {k}" for k, v in sources.items() if v.get("usable_minutes")]
    total = sum(v.get("usable_minutes", 0.0) for v in sources.values())
    return f" ({total:.1f} usable minutes: " + " + ".join(parts) + ")" if parts else ""


# Credit lines of the motion beyond CMU's, by a word in the corpus' source names.
SOURCE_CREDITS = (("accad", "Motion from the Open Motion Project by ACCAD/The Ohio State University (CC BY 3.0)."),
                  ("animated_drawings", "Motion from Meta's AnimatedDrawings (MIT licence)."))


def corpus_credits(corpus) -> str:
    """Credits of the motion beyond CMU's that a prepared corpus holds (its report's sources)."""
    names = " ".join(corpus_sources(corpus)).lower()
    return "".join("\n\n" + line for word, line in SOURCE_CREDITS if word in names)


def write_model_card(path, spec: ModelSpec, summary: dict, model_file: str, evaluations: list[dict] | None = None,
                     bench: dict | None = None, opset: int = DEFAULT_OPSET, quantization: str = "none",
                     real_takes: dict | None = None) -> Path:
    """Fill ``assets/models/MODEL_CARD_TEMPLATE.md`` from a checkpoint summary and evaluation reports;
    ``real_takes`` ({take: ``training.evaluate.real_take_report``}) adds a section before the
    synthetic validation (issue 23: a model is judged on real takes first)."""
    from string import Template

    cfg = spec.config
    wall, cpu = summary.get("wall_time_s"), summary.get("cpu_time_s")
    speed = "(run `python -m noisetail_addon bench --model M.onnx --json B.json` and pass `--bench-json B.json`)"
    if bench:
        lat, thr = bench["latency_batch1_ms"], bench["throughput"]
        speed = (f"Batch 1 (live): {lat['median']:.2f} ms median, {lat['p99']:.2f} ms p99 end to end with "
                 f"{bench['threads']} ONNX Runtime threads on {bench['machine']['cpu']} (load average "
                 f"{[round(x, 1) for x in bench['machine']['load_average'] or []]}); batch {thr['batch']}: "
                 f"{thr['frames_per_s']:.0f} frames/s.")
    values = {
        "model_file": model_file, "num_landmarks": spec.num_landmarks, "layout": spec.layout,
        "num_markers": spec.num_markers, "num_joints": spec.num_landmarks - spec.num_markers, "opset": opset,
        "version": __version__, **architecture_description(cfg),
        "gflop": f"{gflops(cfg, spec.num_landmarks):.3f}", "quantization": quantization,
        "config": config_text(summary.get("config")),
        "corpus": (f"`{summary['corpus']}`" + corpus_minutes(summary["corpus"])) if summary.get("corpus")
        else "random poses (no corpus)",
        "preset": summary.get("preset"), "samples_seen": summary.get("samples_seen"),
        "epochs": f"{summary.get('epochs', 0):.2f}", "epoch_samples": summary.get("epoch_samples", "?"),
        "wall_time": f"{wall / 3600:.2f} h ({wall:.0f} s)" if isinstance(wall, (int, float)) else "?",
        "cpu_time": f"{cpu / 60:.0f} CPU-minutes (process CPU time, all threads)" if isinstance(cpu, (int, float)) else "?",
        "extra_credits": corpus_credits(summary.get("corpus")),
        "calibration": (f"; calibration poses (T, A and between) as {100 * summary['calibration_share']:.0f} % of frames"
                        if summary.get("calibration_share") else ""),
        "machine": summary.get("machine"), "val_set": summary.get("val_set"),
        "selection": selection_text(summary), "warm_start_row": warm_start_row(summary),
        "balance": balance_text(summary.get("balance")) + placement_text(summary.get("placement")),
        "metrics_table": _metrics_table(evaluations or []), "speed": speed,
    }
    text = Template(CARD_TEMPLATE.read_text()).safe_substitute(values)
    real = real_takes_section(real_takes)
    if real:  # the template stays as it is, so the cards without real takes regenerate identically
        text = text.replace("## Validation\n", real + "## Validation\n", 1)
    Path(path).write_text(text)
    return Path(path)


def parity_error(net, path: str | Path, batch: int = 3, seed: int = 0) -> float:
    """max |torch - ORT| over all outputs on random inputs (normalized units): sparse depth maps
    for a UNet; clouds of a point count other than the traced one, some points masked, for a point model."""
    import onnxruntime as ort

    gen = torch.Generator().manual_seed(seed)
    if isinstance(net.config, PointConfig):
        count = EXAMPLE_POINTS + 5
        inputs = (torch.rand(batch, count, 3, generator=gen), (torch.rand(batch, count, generator=gen) > 0.2).float())
        wrapper, names, outputs = PointExportWrapper(net.eval()), POINT_INPUT_NAMES, POINT_OUTPUT_NAMES
    else:
        res = net.config.resolution
        depth = torch.rand(batch, render.NUM_VIEWS, res, res, generator=gen)
        inputs = (depth * (torch.rand(depth.shape, generator=gen) < 0.05),)  # sparse, like rendered markers
        wrapper, names, outputs = ExportWrapper(net.eval()), (INPUT_NAME,), OUTPUT_NAMES
    with torch.no_grad():
        ref = wrapper(*inputs)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(list(outputs), {name: x.numpy() for name, x in zip(names, inputs)})
    return max(float(np.abs(g - r.numpy()).max()) for g, r in zip(got, ref))


if __name__ == "__main__":
    sys.exit(main())
