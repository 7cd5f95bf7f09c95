"""The point-attention landmark family (training/models/points.py): padding invariance, the torch
mirror of the run-time input, the loss and its targets, ONNX export run through the run-time
``LandmarkModel``, calibration poses, the CPU-time budget with its snapshot, and the labeling metric."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the training extra is not installed (torch): pip install -e '.[training]'")

from test_metrics import bench_dir, tiny_corpus  # noqa: F401  (module fixtures)
from noisetail_addon.core import render
from noisetail_addon.core.body import load_body
from training.configs import load_config
from training.models import ModelSpec, build_model, model_config
from training.models.points import marker_assignment_targets, points_from_batch
from training.train import make_synth_source, resolve_layout


@pytest.fixture(scope="module")
def layout():
    return resolve_layout("cmu41", load_body())


def point_cfg(**overrides):
    base = {"model": "points_tiny", "batch_size": 4, "source.calibration_share": 0.25}
    base.update(overrides)
    return load_config("smoke", base)


def tiny_net(layout, seed=0):
    torch.manual_seed(seed)
    return build_model(ModelSpec(model_config("points_tiny"), layout.landmark_labels, layout.num_markers, layout.name))


def test_padding_and_point_order_do_not_change_the_landmarks(layout):
    net = tiny_net(layout).eval()
    gen = torch.Generator().manual_seed(1)
    points = torch.rand(1, 30, 3, generator=gen)
    with torch.no_grad():
        ref = net(points, torch.ones(1, 30))
        padded = torch.cat([points, torch.rand(1, 7, 3, generator=gen)], dim=1)
        mask = torch.cat([torch.ones(1, 30), torch.zeros(1, 7)], dim=1)
        out = net(padded, mask)
        perm = torch.randperm(30, generator=gen)
        shuffled = net(points[:, perm], torch.ones(1, 30))
    assert torch.allclose(out["landmarks"], ref["landmarks"], atol=1e-5)
    assert torch.allclose(out["sigma"], ref["sigma"], atol=1e-5)
    assert out["assignment"][0, :, 30:-1].max() < 1e-6  # padding never gets weight
    assert torch.allclose(shuffled["landmarks"], ref["landmarks"], atol=1e-5)  # a set, not a sequence
    assert torch.allclose(out["assignment"].sum(-1), torch.ones(1, len(layout.landmark_labels)), atol=1e-5)


def test_torch_points_mirror_the_core_run_time_input(layout):
    cfg = point_cfg()
    source = make_synth_source(cfg, load_body(), layout, torch.device("cpu"), 3)
    batch = source.sample(6)
    assert batch.depth.numel() == 0  # a point model's batches skip the depth views
    points, keep = points_from_batch(batch)
    ref_points, ref_keep, params = render.normalized_cloud(batch.cloud.numpy(), batch.mask.numpy())
    assert np.array_equal(keep.numpy(), ref_keep)
    assert np.allclose(points.numpy(), ref_points, atol=2e-5)
    assert np.allclose(batch.centre.numpy(), params.centre, atol=1e-5)


def test_assignment_targets_point_at_each_markers_own_point(layout):
    source = make_synth_source(point_cfg(), load_body(), layout, torch.device("cpu"), 5)
    batch = source.sample(4)
    num_points = batch.cloud.shape[1]
    target = marker_assignment_targets(batch, num_points)
    assert target.shape == (4, layout.num_markers)
    for b in range(4):
        for m in range(layout.num_markers):
            t = int(target[b, m])
            if t < num_points:
                assert int(batch.cloud_labels[b, t]) == batch.input_labels.index(batch.landmark_labels[m])
            else:  # occluded: its label is nowhere in the cloud
                label = batch.input_labels.index(batch.landmark_labels[m])
                assert not (batch.cloud_labels[b] == label).any()


def test_point_loss_learns_a_fixed_batch(layout):
    from training.losses import landmark_loss

    cfg = point_cfg()
    source = make_synth_source(cfg, load_body(), layout, torch.device("cpu"), 0)
    batch = source.sample(4)
    net = tiny_net(layout).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses, threads = [], torch.get_num_threads()
    torch.set_num_threads(1)  # tiny ops: extra threads only wait on each other (and on a busy machine, long)
    try:
        for _ in range(80):
            loss, parts = landmark_loss(net(*points_from_batch(batch)), batch, cfg.loss)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
    finally:
        torch.set_num_threads(threads)
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.5 * losses[0]
    assert {"js", "welsch", "rmse_norm", "assign_acc"} <= set(parts)


def test_export_and_run_time_model_on_clouds_of_any_size(layout, tmp_path):
    pytest.importorskip("onnx")
    from noisetail_addon.core.infer import LandmarkModel
    from training.export import export_model, parity_error

    net = tiny_net(layout)
    path = export_model(net, tmp_path / "p.onnx", training={"note": "test"})
    assert parity_error(net, path) < 1e-4
    model = LandmarkModel(path, threads=1)
    assert model.is_point_model
    rng = np.random.default_rng(0)
    clouds = [rng.normal([0, 1, 0], 0.4, (n, 3)) for n in (41, 12, 55)]
    est = model.predict(clouds)
    assert est.positions.shape == (3, len(layout.landmark_labels), 3)
    assert np.isfinite(est.positions).all() and (est.sigma > 0).all()
    assert est.assignment.shape == (3, len(layout.landmark_labels), 56)
    one = model.predict_frame(clouds[1])  # batch 1 gives the batched answer
    assert np.allclose(one.positions[0], est.positions[1], atol=1e-4)
    empty = model.predict([np.zeros((0, 3))])  # nothing seen: an answer, not a crash
    assert np.isfinite(empty.positions).all()
    meta = model.metadata
    assert meta.input_kind == "points" and json.loads(meta.raw["noisetail.training"]) == {"note": "test"}


def test_calibration_poses_raise_the_arms_between_the_sides_and_the_t():
    from training.synth.calibration import ARM_DOWN, CalibrationPoseMix, calibration_poses
    from training.synth.motion import RandomPoseSource

    body = load_body()
    rng = np.random.default_rng(0)
    poses, trans = calibration_poses(200, rng)
    out = body.forward(np.zeros((200, body.num_betas)), poses.astype(np.float64), trans.astype(np.float64))
    joints = out.joints
    names = body.joint_names
    shoulder, wrist = joints[:, names.index("left_shoulder")], joints[:, names.index("left_wrist")]
    drop = shoulder[:, 1] - wrist[:, 1]
    assert drop.min() > -0.2 and drop.max() > 0.35  # from a little above the T to hanging
    head, pelvis = joints[:, names.index("head")], joints[:, names.index("pelvis")]
    assert (head[:, 1] > pelvis[:, 1] + 0.4).all()  # standing
    assert ARM_DOWN > 1.0
    mix = CalibrationPoseMix(RandomPoseSource(16), 0.3)
    frames = mix.sample(2000, np.random.default_rng(1))
    replaced = np.abs(frames.poses[:, 0, [0, 2]]).max(axis=1) == 0  # calibration roots are exactly upright
    assert 0.25 < replaced.mean() < 0.35


def test_cpu_budget_stops_the_run_and_keeps_its_snapshot(tiny_corpus, tmp_path):  # noqa: F811
    from training.trainer import LAST, Trainer, snapshot_name

    cfg = point_cfg(**{"source.corpus": str(tiny_corpus), "epochs": 1000, "max_cpu_s": 3.0,
                       "snapshot_cpu_s": [1.0], "val.frames": 8, "epoch_samples": 64})
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    summary = trainer.run()
    # The run stops once its CPU time reaches the budget (checked after every step): never before
    # it. How far past it the last step ends depends on the machine, so it is not bounded here.
    assert summary["cpu_time_s"] >= 3.0
    assert summary["steps"] < cfg.total_steps  # the CPU budget, not the schedule, ended it
    snap = torch.load(tmp_path / "run" / snapshot_name(1.0), map_location="cpu", weights_only=False)
    assert 1.0 <= snap["cpu_s"] < summary["cpu_time_s"] and snap["step"] < summary["steps"]
    resumed = Trainer(cfg, tmp_path / "run", resume=True, progress=False)
    assert resumed.step == summary["steps"] and resumed.snapshots_taken == [1.0]
    assert (tmp_path / "run" / LAST).exists()


def test_labeling_metric_counts_right_wrong_and_ghost_labels():
    from training.metrics import labeling_metrics

    rng = np.random.default_rng(0)
    markers = rng.uniform(-1, 1, (3, 5, 3))
    ghosts = rng.uniform(3, 4, (3, 2, 3))  # far from every marker
    cloud = np.concatenate([markers, ghosts, np.full((3, 1, 3), np.nan)], axis=1)
    truth = np.array([[0, 1, 2, 3, 4, -1, -1, -1]] * 3)
    perfect = labeling_metrics(markers, cloud, truth)
    assert perfect["accuracy"] == 1.0 and perfect["ghost_labeled"] == 0.0
    assert perfect["marker_points"] == 15 and perfect["ghost_points"] == 6
    swapped = markers.copy()
    swapped[:, [0, 1]] = markers[:, [1, 0]]
    half = labeling_metrics(swapped, cloud, truth)
    assert half["accuracy"] == pytest.approx(9 / 15)
    one_hot = np.zeros((3, 5, 9))
    one_hot[:, np.arange(5), np.arange(5)] = 1.0
    assert labeling_metrics(markers, cloud, truth, assignment=one_hot)["assignment_accuracy"] == 1.0

