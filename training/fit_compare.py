"""Fitting comparison (paper Table 5 / supplement Table 6): plain vs Barron vs noise-aware fits.

    python -m training.fit_compare [--bench DIR] [--frames 300] [--noise nd nm both model]
                                   [--model M.onnx] [--methods plain barron ours_m ours_mj ...] [--json out.json]

Each benchmark frame is fitted on its own (shape, pose and translation per frame, cold start, as
the paper fits TH2 scans) to noisy landmarks, and the fitted body is compared with the frame's
ground-truth body. Noise (stand-ins for the two noises, plus the real model with ``--model``):

* ``nd`` — noise on the data: the benchmark's own input corruption (``training.data benchset``:
  occlusion, shift, jitter of the *markers*; ghosts do not apply to labeled landmarks) and, for
  the joints (which a model would output), the same shift/jitter law without occlusion;
* ``nm`` — noise of the model: ``core.fit.synthetic.model_noise`` on every landmark (a fixed
  random scale per landmark, 3-15 mm, joints 1.5x; 4% gross outliers of 5-25 cm);
* ``both`` — the model's noise on top of the data's; occluded markers are "completed" with twice
  the model noise instead of missing (a model outputs every landmark).
* ``model`` (with ``--model``) — the real thing: the landmark model's output on the benchmark's own
  corrupted, unlabeled clouds (ghosts included), its per-landmark sigma seeding the noise-aware
  fits. On a ``clean`` benchset that is the model's noise alone (n_m), on ``paper``/``heavy`` both.

Without ``--bench`` the frames are synthetic (poses from the shipped pose prior, shapes N(0, I))
with the same keys a benchset holds. Metrics over the 24 joints of the fitted vs true body:
RMSE (mm, per frame sqrt(mean |e|^2), averaged), MAE (mean geodesic error of the local joint
rotations, degrees), PCK1/3/7 (% of joints within 10/30/70 mm); also the marker RMSE.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from noisetail_addon.core.body import load_body
from noisetail_addon.core.fit.noise_aware import BodyFitter, FitOptions
from noisetail_addon.core.fit.prior import load_pose_prior
from noisetail_addon.core.fit.synthetic import data_noise, model_noise
from noisetail_addon.core.layouts import LayoutLandmarks, load_layout
from noisetail_addon.core.rotations import axis_angle_to_matrix

PAPER_BOTH = {"plain": (23.80, 2.03), "barron": (24.87, 1.94), "ours_m": (22.40, 1.79), "ours_mj": (21.90, 1.52)}
PCK_THRESHOLDS_MM = (10, 30, 70)
# Data-noise law for the joints (the "paper" preset's shift: U{1, 8} landmarks by U(-2, 2) cm).
JOINT_SHIFT = {"paper": dict(shift_prob=0.8, shift_count=8, shift_max=0.02, jitter_sigma=0.0),
               "heavy": dict(shift_prob=0.9, shift_count=20, shift_max=0.04, jitter_sigma=0.005),
               "clean": dict(shift_prob=0.0, shift_count=1, shift_max=0.0, jitter_sigma=0.0)}


def method_table(base: FitOptions) -> dict[str, FitOptions]:
    """The compared fits: the paper's four rows and NoiseTail's extras."""
    return {
        "plain": replace(base, method="plain", use="markers"),
        "barron": replace(base, method="barron", use="markers"),
        "ours_m": replace(base, method="noise_aware", use="markers"),
        "ours_mj": replace(base, method="noise_aware", use="both"),
        "plain_mj": replace(base, method="plain", use="both"),
        "ours_mj_paper_staging": replace(base, method="noise_aware", use="both", stage2_translation=False),
        "ours_mj_fixed_floor": replace(base, method="noise_aware", use="both", sigma_floor_relative=0.0,
                                       sigma_min=0.005),
        "ours_mj_lbfgs": replace(base, method="noise_aware", use="both", solver="lbfgs"),
    }


# ---------------------------------------------------------------------------- data
def load_bench(path: Path, frames: int | None) -> dict:
    files = sorted(path.glob("frames_*.npz"))
    if not files:
        raise FileNotFoundError(f"{path}: no frames_*.npz (a 'training.data benchset' output)")
    parts = []
    for f in files:
        with np.load(f, allow_pickle=False) as data:
            parts.append({k: data[k] for k in data.files if k != "landmark_labels"})
    bench = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    meta = json.loads((path / "bench.json").read_text()) if (path / "bench.json").exists() else {}
    bench["preset"] = meta.get("preset", "paper")
    bench["layout_path"] = (meta.get("layout") or {}).get("path")
    if frames is not None:
        for k, v in list(bench.items()):
            if isinstance(v, np.ndarray) and len(v) >= frames:
                bench[k] = v[:frames]
    return bench


def synthetic_bench(body, layout, prior, frames: int, rng: np.random.Generator) -> dict:
    """Frames with a benchset's keys: poses from the prior, shapes N(0, I), the markers corrupted
    with the paper preset's law (cloud + cloud_labels; no ghosts: unlabeled points do not matter
    to a labeled fit)."""
    marks = LayoutLandmarks(body, layout)
    poses = np.zeros((frames, body.num_joints, 3))
    poses[:, prior.joints] = prior.sample(frames, rng).reshape(frames, -1, 3)
    poses[:, 0] = np.stack([rng.normal(0, 0.2, frames), rng.uniform(-np.pi, np.pi, frames), rng.normal(0, 0.2, frames)], -1)
    trans = rng.normal(0, 0.5, (frames, 3))
    betas = rng.normal(0, 1, (frames, body.num_betas))
    landmarks = marks(betas, poses, trans)
    num_markers = layout.num_markers
    noisy, _ = data_noise(landmarks[:, :num_markers], num_markers, rng, landmark_shift=False)
    visible = np.isfinite(noisy).all(-1)
    return {"landmarks": landmarks, "poses": poses, "trans": trans, "betas": betas,
            "cloud": np.where(visible[..., None], noisy, np.nan),
            "mask": visible, "cloud_labels": np.where(visible, np.arange(num_markers)[None], -2).astype(np.int16),
            "preset": "paper", "layout_path": None}


def observed_markers(bench: dict, num_markers: int) -> np.ndarray:
    """(N, M, 3) each marker's observed (corrupted) position from the cloud and its labels, NaN if occluded."""
    cloud, labels = bench["cloud"].astype(np.float64), bench["cloud_labels"]
    out = np.full((len(cloud), num_markers, 3), np.nan)
    rows, cols = np.nonzero(labels >= 0)
    out[rows, labels[rows, cols]] = cloud[rows, cols]
    return out


def model_output(bench: dict, model, layout, batch: int = 64) -> tuple[np.ndarray, np.ndarray | None]:
    """The landmark model on the benchmark's clouds: (landmarks (N, L, 3), sigma (N, L) or None)."""
    from noisetail_addon.core.pipeline import model_landmarks

    cloud = np.where(bench["mask"][..., None], bench["cloud"].astype(np.float64), np.nan)
    landmarks, sigma, _ = model_landmarks(model, cloud, np.ones(len(cloud), bool), batch, layout)
    return landmarks, sigma


def noisy_landmarks(bench: dict, num_markers: int, setting: str, rng: np.random.Generator) -> np.ndarray:
    clean = bench["landmarks"].astype(np.float64)
    num_landmarks = clean.shape[1]
    if setting == "nm":
        return model_noise(clean, rng, num_markers=num_markers)[0]
    markers = observed_markers(bench, num_markers)
    joints, _ = data_noise(clean[:, num_markers:], 0, rng, occlusion_prob=0.0,
                           **JOINT_SHIFT.get(bench.get("preset", "paper"), JOINT_SHIFT["paper"]))
    data = np.concatenate([markers, joints], axis=1)
    if setting == "nd":
        return data
    # both: the model sees noisy data; it completes occluded markers (with larger error)
    occluded = ~np.isfinite(data).all(-1)
    base = np.where(occluded[..., None], clean, data)
    noisy, scales, _ = model_noise(base, rng, num_markers=num_markers)
    extra = rng.normal(size=clean.shape) * scales[None, :, None]
    return np.where(occluded[..., None], noisy + extra, noisy)


# ---------------------------------------------------------------------------- metrics
def geodesic_degrees(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    cos = (np.einsum("...ij,...ij->...", r1, r2) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def metrics(body, marks, fit, bench) -> dict:
    gt_out = body.forward(bench["betas"], bench["poses"], bench["trans"])
    est_out = body.forward(fit.betas, fit.rot_local, fit.trans)
    err = np.linalg.norm(est_out.joints - gt_out.joints, axis=-1) * 1e3  # (N, J) mm
    num_markers = marks.layout.num_markers
    est_markers = marks(fit.betas, fit.rot_local, fit.trans)[:, :num_markers]
    marker_err = np.linalg.norm(est_markers - bench["landmarks"][:, :num_markers], axis=-1) * 1e3
    angles = geodesic_degrees(axis_angle_to_matrix(bench["poses"].astype(np.float64)), fit.rot_local)
    out = {"rmse_mm": float(np.mean(np.sqrt((err ** 2).mean(1)))), "mae_deg": float(angles.mean()),
           "marker_rmse_mm": float(np.mean(np.sqrt((marker_err ** 2).mean(1)))),
           "joint_median_mm": float(np.median(err))}
    for t in PCK_THRESHOLDS_MM:
        out[f"pck{t // 10}"] = float((err < t).mean() * 100)
    return out


def run(args) -> dict:
    body = load_body(args.body)
    prior = load_pose_prior(args.prior)
    rng = np.random.default_rng(args.seed)
    if args.bench:
        bench = load_bench(Path(args.bench), args.frames)
        layout = load_layout(args.layout or bench.get("layout_path") or "cmu41_anatomical", body)
        source = str(args.bench)
    else:
        layout = load_layout(args.layout or "cmu41_anatomical", body)
        bench = synthetic_bench(body, layout, prior, args.frames or 300, rng)
        source = "synthetic"
    marks = LayoutLandmarks(body, layout)
    fast = marks
    base = FitOptions(stage1_iterations=args.stage1, stage2_iterations=args.stage2, lbfgs_chunk=1)
    table = method_table(base)
    methods = args.methods or ["plain", "barron", "ours_m", "ours_mj"]
    results = {"source": source, "frames": int(len(bench["poses"])), "layout": layout.name, "prior": prior.name,
               "seed": args.seed, "settings": {}}
    model = None
    if args.model:
        from noisetail_addon.core.infer import LandmarkModel
        model = LandmarkModel(args.model)
        if model.labels != layout.landmark_labels:
            raise SystemExit(f"error: {args.model} predicts layout {model.metadata.layout}, the benchmark uses "
                             f"{layout.name}: pass --layout {model.metadata.layout} and a benchset of that layout")
        results["model"] = str(args.model)
    settings = list(args.noise) + (["model"] if model is not None and "model" not in args.noise else [])
    for setting in settings:
        sigma_seed = None
        if setting == "model":
            if model is None:
                raise SystemExit("error: --noise model needs --model M.onnx")
            targets, sigma_seed = model_output(bench, model, layout)
        else:
            targets = noisy_landmarks(bench, layout.num_markers, setting, np.random.default_rng(args.seed + 1))
        rows = {}
        for name in methods:
            options = table[name]
            fitter = BodyFitter(fast, prior, options)
            started, cpu = time.perf_counter(), time.process_time()
            fits = [fitter.fit(targets[s:s + args.batch],
                               sigma_seed=None if sigma_seed is None else sigma_seed[s:s + args.batch])
                    for s in range(0, len(targets), args.batch)]
            fit = _concat(fits)
            row = metrics(body, marks, fit, bench)
            row["ms_per_frame"] = (time.perf_counter() - started) / len(targets) * 1e3
            row["cpu_ms_per_frame"] = (time.process_time() - cpu) / len(targets) * 1e3
            if fit.alpha is not None:
                row["barron_alpha_median"] = float(np.median(fit.alpha))
            rows[name] = row
            print(f"[{setting}] {name:24s} RMSE {row['rmse_mm']:6.2f} mm  MAE {row['mae_deg']:5.2f} deg  "
                  f"PCK1 {row['pck1']:5.1f}  PCK3 {row['pck3']:5.1f}  PCK7 {row['pck7']:5.1f}  "
                  f"markers {row['marker_rmse_mm']:6.2f} mm  ({row['ms_per_frame']:.0f} ms/frame)", flush=True)
        results["settings"][setting] = rows
    return results


def _concat(fits):
    first = fits[0]
    out = replace(first)
    for name in ("rot_local", "trans", "betas", "sigma", "residuals", "energy"):
        setattr(out, name, np.concatenate([getattr(f, name) for f in fits]))
    out.alpha = None if first.alpha is None else np.concatenate([f.alpha for f in fits])
    return out


def format_table(results: dict) -> str:
    lines = [f"Fit comparison on {results['source']} ({results['frames']} frames, layout {results['layout']}, "
             f"prior {results['prior']})", "",
             f"| noise | method | RMSE (mm) | MAE (deg) | PCK1 | PCK3 | PCK7 | marker RMSE (mm) |",
             "|---|---|---|---|---|---|---|---|"]
    for setting, rows in results["settings"].items():
        for name, r in rows.items():
            lines.append(f"| {setting} | {name} | {r['rmse_mm']:.2f} | {r['mae_deg']:.2f} | {r['pck1']:.1f} | "
                         f"{r['pck3']:.1f} | {r['pck7']:.1f} | {r['marker_rmse_mm']:.2f} |")
    lines += ["", "Paper (THuman 2.0, both noises): " + ", ".join(
        f"{k} {v[0]} mm / {v[1]} deg" for k, v in PAPER_BOTH.items())]
    return "\n".join(lines)


def timing(frames: int = 1200, fps: float = 120.0, seed: int = 0, repeats: int = 2) -> dict:
    """ms per frame of the per-frame stage on a synthetic take (model-like noise), warm-started, with
    the same-run baseline: ``frame_lm.fit_poses`` (the existing LM, dense Jacobian) warm-started
    from the previous frame's solution with the same total iteration count."""
    from noisetail_addon.core.fit.frame_lm import PoseFitOptions, fit_poses
    from noisetail_addon.core.fit.prior import GaussianPosePrior
    from noisetail_addon.core.fit.synthetic import smooth_motion
    from noisetail_addon.core.fit.take_fit import TakeFitOptions, fit_take

    body = load_body()
    layout = load_layout("cmu41_anatomical", body)
    marks = LayoutLandmarks(body, layout)
    rng = np.random.default_rng(seed)
    poses, trans = smooth_motion(GaussianPosePrior.isotropic(0.3), frames, fps, rng, pose_scale=0.6)
    betas = rng.normal(0, 1, body.num_betas)
    noisy = model_noise(marks(betas, poses, trans), rng, num_markers=layout.num_markers)[0]
    fitter = BodyFitter(marks, load_pose_prior(), FitOptions())
    options = TakeFitOptions()  # the shape is fitted first (its time is not counted here)
    out = {"frames": frames, "fps": fps, "landmarks": layout.num_landmarks, "runs": []}
    for _ in range(repeats):
        fit = fit_take(fitter, noisy, options=options)
        solved = fit.solved.sum()
        ours_wall, ours_cpu = fit.timings["frames_s"] / solved * 1e3, fit.timings["frames_cpu_s"] / solved * 1e3
        # baseline: the same warm starts (previous frame's solution), 5 LM iterations, batched
        init_rot = np.concatenate([fit.rot_local[:1], fit.rot_local[:-1]])
        init_trans = np.concatenate([fit.trans[:1], fit.trans[:-1]])
        started, cpu = time.perf_counter(), time.process_time()
        fit_poses(marks, noisy, betas, init_rot, init_trans,
                  options=PoseFitOptions(iterations=options.warm_stage1 + options.warm_stage2, jacobian="dense"))
        base_wall = (time.perf_counter() - started) / frames * 1e3
        base_cpu = (time.process_time() - cpu) / frames * 1e3
        joints_err = np.linalg.norm(body.forward(fit.betas, fit.rot_local, fit.trans).joints
                                    - body.forward(betas, poses, trans).joints, axis=-1)
        out["runs"].append({"ours_ms_wall": ours_wall, "ours_ms_cpu": ours_cpu, "baseline_ms_wall": base_wall,
                            "baseline_ms_cpu": base_cpu, "speedup_wall": base_wall / ours_wall,
                            "speedup_cpu": base_cpu / ours_cpu, "cold_frames": int(fit.cold.sum()),
                            "shape_stage_s": fit.timings["shape_s"],
                            "joint_rmse_mm": float(np.sqrt((joints_err ** 2).mean()) * 1e3)})
        print(json.dumps(out["runs"][-1]), flush=True)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.fit_compare", description=__doc__.splitlines()[0])
    parser.add_argument("--bench", default=None, help="benchset directory (default: synthetic frames)")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--noise", nargs="+", default=["nd", "nm", "both"], choices=("nd", "nm", "both", "model"))
    parser.add_argument("--model", default=None, help="landmark model .onnx: adds the 'model' setting (its real "
                        "output on the benchmark's clouds)")
    parser.add_argument("--methods", nargs="+", default=None, help="subset of: " + ", ".join(method_table(FitOptions())))
    parser.add_argument("--layout", default=None)
    parser.add_argument("--body", default=None)
    parser.add_argument("--prior", default=None, help="pose prior npz or 'isotropic' (default: shipped)")
    parser.add_argument("--stage1", type=int, default=40)
    parser.add_argument("--stage2", type=int, default=20)
    parser.add_argument("--batch", type=int, default=100, help="frames fitted side by side")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None)
    parser.add_argument("--timing", action="store_true", help="only time the per-frame stage (warm-started) "
                        "against frame_lm.fit_poses on a synthetic take")
    args = parser.parse_args(argv)
    if args.timing:
        results = timing(seed=args.seed)
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
        return 0
    results = run(args)
    print()
    print(format_table(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
