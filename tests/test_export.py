"""ONNX export (training/export.py), run-time inference (core/infer) and the bench CLI (core/bench)."""

import json
from types import SimpleNamespace

import numpy as np
import onnxruntime as ort
import pytest

torch = pytest.importorskip("torch", reason="the training extra is not installed (torch): pip install -e '.[training]'")
onnx = pytest.importorskip("onnx", reason="the training extra is not installed (onnx): pip install -e '.[training]'")

from noisetail_addon.core import render
from noisetail_addon.core.body import load_body
from noisetail_addon.core.infer import LandmarkModel, ModelFormatError, pad_clouds
from training.export import (
    INPUT_NAME, METADATA_KEYS, OUTPUT_NAMES, export_model, parity_error, quantize, write_model_card,
)
from training.models import ExportWrapper, ModelSpec, build_model, model_config
from training.train import resolve_layout


def randomized_net(layout, name="tiny", seed=0):
    """A model with random weights *and* random batch-norm statistics (so folding is exercised)."""
    torch.manual_seed(seed)
    net = build_model(ModelSpec(model_config(name), layout.landmark_labels, layout.num_markers, layout.name))
    gen = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.rand(m.running_mean.shape, generator=gen) * 0.2 - 0.1)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=gen) + 0.5)
            m.weight.data.copy_(torch.rand(m.weight.shape, generator=gen) + 0.5)
    return net.eval()


@pytest.fixture(scope="module")
def body():
    return load_body()


@pytest.fixture(scope="module")
def layout(body):
    return resolve_layout("cmu41", body)


@pytest.fixture(scope="module")
def exported(tmp_path_factory, layout):
    net = randomized_net(layout)
    path = export_model(net, tmp_path_factory.mktemp("onnx") / "tiny.onnx",
                        training={"config": "test", "corpus": None, "samples_seen": 0})
    return net, path


def test_parity_torch_vs_onnxruntime(exported):
    net, path = exported
    assert parity_error(net, path, batch=3) <= 1e-4
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for batch in (1, 5):  # dynamic batch
        depth = np.random.default_rng(batch).random((batch, 2, 32, 32), dtype=np.float32)
        lm, sg = session.run(list(OUTPUT_NAMES), {INPUT_NAME: depth})
        with torch.no_grad():
            ref_lm, ref_sg = ExportWrapper(net)(torch.as_tensor(depth))
        assert lm.shape == (batch, net.spec.num_landmarks, 3)
        assert np.abs(lm - ref_lm.numpy()).max() <= 1e-4 and np.abs(sg - ref_sg.numpy()).max() <= 1e-4


def test_graph_contents_and_metadata(exported, layout):
    _, path = exported
    model = onnx.load(str(path))
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    ops = {n.op_type for n in model.graph.node}
    assert {"Softmax", "ReduceSum", "Conv", "Resize"} <= ops  # softmax / centre of mass / fusion in-graph
    props = {p.key: p.value for p in model.metadata_props}
    assert set(METADATA_KEYS) <= set(props)
    assert json.loads(props["noisetail.landmark_labels"]) == layout.landmark_labels
    assert int(props["noisetail.num_markers"]) == layout.num_markers
    assert int(props["noisetail.resolution"]) == 32
    assert json.loads(props["noisetail.normalization"])["fill"] == render.FILL
    assert json.loads(props["noisetail.training"])["config"] == "test"
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param == "batch" and [d.dim_value for d in dims[1:]] == [2, 32, 32]


def test_landmark_model_matches_the_torch_pipeline(exported, layout):
    net, path = exported
    rng = np.random.default_rng(3)
    clouds = [rng.normal(0, 0.4, (n, 3)) + [0, 1, 0] for n in (30, 41, 12)]
    lm = LandmarkModel(path, threads=1, batch_size=2)
    assert lm.labels == layout.landmark_labels and lm.num_markers == layout.num_markers
    est = lm.predict(clouds)
    assert est.positions.shape == (3, len(layout.landmark_labels), 3)
    assert est.markers.shape[1] == layout.num_markers and est.joints.shape[1] == len(layout.joints)
    assert ((est.confidence > 0) & (est.confidence <= 1)).all()
    padded, _ = pad_clouds(clouds)
    depth, params = render.render_input(padded, None, render.RenderConfig(32))
    with torch.no_grad():
        ref_norm, ref_sigma = ExportWrapper(net)(torch.as_tensor(depth))
    ref = params.invert(ref_norm.numpy().astype(np.float64))
    assert np.abs(est.positions - ref).max() <= 1e-4 * params.scale.max()
    assert np.allclose(est.sigma, ref_sigma.numpy() * params.scale[:, None, None], atol=1e-5)
    one = lm.predict_frame(clouds[1])
    assert np.allclose(one.positions[0], est.positions[1], atol=1e-6)


def test_model_with_other_normalization_is_refused(exported, tmp_path):
    _, path = exported
    model = onnx.load(str(path))
    for p in model.metadata_props:
        if p.key == "noisetail.normalization":
            data = json.loads(p.value)
            data["fill"] = 0.5
            p.value = json.dumps(data)
    bad = tmp_path / "bad.onnx"
    onnx.save(model, str(bad))
    with pytest.raises(ModelFormatError, match="fill"):
        LandmarkModel(bad, threads=1)


def test_dynamic_int8_quantization_keeps_metadata(exported, tmp_path):
    net, path = exported
    q = quantize(path, tmp_path / "q.onnx", "dynamic")
    lm = LandmarkModel(q, threads=1)
    assert lm.metadata.quantization == "dynamic"
    out = lm.predict([np.random.default_rng(0).normal(0, 0.4, (40, 3))])
    assert np.isfinite(out.positions).all()


def test_bench_cli_and_model_card(exported, tmp_path, capsys):
    from noisetail_addon.core.bench import add_bench_parser
    import argparse

    _, path = exported
    parser = argparse.ArgumentParser()
    add_bench_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["bench", "--model", str(path), "--json", str(tmp_path / "b.json"), "--frames", "10",
                              "--batch", "8", "--threads", "1"])
    assert args.run(args) == 0
    report = json.loads((tmp_path / "b.json").read_text())
    for key in ("latency_batch1_ms", "ort_batch1_ms", "throughput"):
        assert key in report
    assert report["latency_batch1_ms"]["p99"] >= report["latency_batch1_ms"]["median"] > 0
    assert report["throughput"]["batch"] == 8 and report["throughput"]["frames_per_s"] > 0
    net, _ = exported
    card = write_model_card(tmp_path / "card.md", net.spec, {"config": "test", "wall_time_s": 10.0}, "tiny.onnx",
                            bench=report)
    text = card.read_text()
    assert "mocap.cs.cmu.edu" in text and "NSF EIA-0196217" in text and "$" not in text.split("## Limitations")[0]


def test_card_counts_a_warm_start_and_names_the_exported_checkpoint():
    from training.ablate import variant_config
    from training.export import balance_text, config_text, selection_text, training_summary, warm_start_row

    before = {"summary": {"config": "cpu_points", "samples_seen": 1000, "cpu_time_s": 600.0}, "config": {"source": {}}}
    ckpt = {"summary": {"config": "ablation_ours", "samples_seen": 500, "cpu_time_s": 300.0, "val_set": "bench:v",
                        "best": {"step": 7}},
            "step": 9, "config": {"source": {"kind": "balanced",
                                             "balance": {"weights": True, "oversample_share": 0.25, "method": "slerp"}}}}
    summary = training_summary(ckpt, [("prev/best.pt", before)])
    row = warm_start_row(summary)
    assert "prev/best.pt" in row and "1000 samples" in row and "in all: 15 CPU-minutes, 1500 samples" in row
    assert "the last checkpoint (step 9" in selection_text(summary) and "at step 7" in selection_text(summary)
    assert "slerp oversampling" in balance_text(summary["balance"]) and "relevance weights" in balance_text(summary["balance"])
    # a chain of warm starts counts every stage
    first = {"summary": {"config": "cpu_points", "samples_seen": 4000, "cpu_time_s": 1200.0}, "config": {"source": {}}}
    chained = training_summary(ckpt, [("run1/best.pt", first), ("prev/best.pt", before)])
    row = warm_start_row(chained)
    assert "in all: 35 CPU-minutes, 5500 samples" in row and "`run1/best.pt` (4000 samples, 20 CPU-minutes)" in row
    assert chained["warm_start"]["checkpoint"] == "prev/best.pt" and len(chained["warm_start"]["stages"]) == 2
    plain = training_summary({"summary": {"best": {"step": 9}}, "step": 9, "config": {"source": {}}})
    assert warm_start_row(plain) == "" and selection_text(plain).endswith("at step 9") and "balance" not in plain
    # the card names an ablation run's variant file, from the name training.ablate gave the run
    args = SimpleNamespace(corpus=None, relevance=None, prior=None, bench_common=None, budget_steps=2,
                           budget_cpu_minutes=None, budget_minutes=None, config="smoke")
    name = variant_config("ours", args, {}, seed=1).name
    assert "`training/configs/balanced_ours.json`" in config_text(name)
    assert config_text("smoke") == "`smoke` (`training/configs`)" and config_text("nowhere") == "`nowhere`"


def test_card_gives_the_real_takes_first_and_the_wide_placement(exported, tmp_path):
    from training.export import placement_text, training_summary

    net, _ = exported
    ckpt = {"summary": {"config": "cpu_points_wide"}, "step": 3,
            "config": {"source": {"synth": {"placement": {"prob": 0.8, "missing_prob": 0.1}}}}}
    summary = training_summary(ckpt)
    assert summary["placement"]["prob"] == 0.8
    text = placement_text(summary["placement"])
    assert "80 % of samples" in text and "LTHI/RTHI/LSHN/RSHN/LFRM/RFRM" in text and "p = 0.1" in text
    assert placement_text(None) == "" and "placement" not in training_summary({"config": {"source": {}}})
    limbs = {name: {"on_own_pct": 99.0} for name in ("left_leg", "right_leg", "left_arm", "right_arm", "torso_head")}
    report = {"frames": 10, "radius_mm": 30.0, "median_error_mm": 1.5, "markers_on_own_pct": 98.0, "limbs": limbs,
              "swaps_pct": {"legs_swapped": 0.0, "arms_swapped": 0.0, "feet_swapped": 0.0, "half_turn": None,
                            "mirrored": 0.0}}
    card = write_model_card(tmp_path / "card.md", net.spec, summary, "tiny.onnx",
                            real_takes={"../shared/data/c3d/01_01.c3d": report}).read_text()
    assert card.index("## Real takes (the network alone)") < card.index("## Validation")
    assert "| 01_01.c3d | 10 | 1.5 | 98.0 | 99.0 |" in card and "within 30 mm" in card
    assert "wide per-subject marker placement" in card
    plain = write_model_card(tmp_path / "plain.md", net.spec, {"config": "test"}, "tiny.onnx").read_text()
    assert "## Real takes" not in plain and "wide per-subject" not in plain
