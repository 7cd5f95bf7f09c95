"""Fit the simple pose prior (a Gaussian mixture over the 21 body-joint axis-angles) to the corpus.

    python -m training.prior.gmm --corpus /tmp/nt_corpus [--components 4] [--split train]
        [--out noisetail_addon/assets/priors/pose_gmm.npz] [--fps 10] [--no-mirror]

Reads every clip of the split (``splits.json``; all clips without one), keeps about ``--fps``
frames per second (neighbouring frames are near duplicates), adds left/right mirrored poses (the
corpus is not balanced between sides), fits ``--components`` full-covariance Gaussians by EM
(k-means++ start, a small ridge), and reports the average log-likelihood on the held-out split
(``--eval-split``, default val) against a single Gaussian. The result is what
``noisetail_addon.core.fit.prior.GaussianPosePrior`` loads; the fitter falls back to a weak
isotropic prior when no file is shipped. numpy only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from noisetail_addon.core.body import SMPL_JOINT_NAMES
from noisetail_addon.core.fit.prior import BODY_JOINTS, COVARIANCE_RIDGE, DEFAULT_PRIOR_FILE, GaussianPosePrior

CMU_NOTICE = ("Fitted to motion from the CMU Graphics Lab Motion Capture Database (mocap.cs.cmu.edu). "
              "The database was created with funding from NSF EIA-0196217.")


def clip_files(corpus: Path, split: str | None) -> list[Path]:
    every = sorted(corpus.rglob("*.npz"))
    splits_path = corpus / "splits.json"
    if split is None or not splits_path.exists():
        return every
    splits = json.loads(splits_path.read_text())
    by_stem = {p.stem: p for p in every}
    return [by_stem[Path(str(e)).stem] for e in splits[split] if Path(str(e)).stem in by_stem]


def load_poses(files: list[Path], fps: float | None) -> np.ndarray:
    """(N, 24, 3) axis-angle poses, subsampled to about ``fps`` frames per second."""
    out = []
    for path in files:
        with np.load(path, allow_pickle=False) as data:
            poses = data["poses"].astype(np.float64)
            rate = float(data["fps"]) if "fps" in data.files else 30.0
        step = max(1, int(round(rate / fps))) if fps else 1
        out.append(poses[::step])
    return np.concatenate(out) if out else np.zeros((0, 24, 3))


def mirror_poses(poses: np.ndarray, joint_names=SMPL_JOINT_NAMES) -> np.ndarray:
    """Left/right mirror (x -> -x) of local axis-angle poses: swap sides, (x, y, z) -> (x, -y, -z)."""
    index = {n: i for i, n in enumerate(joint_names)}
    swap = [index.get(n.replace("left", "#").replace("right", "left").replace("#", "right"), i)
            for i, n in enumerate(joint_names)]
    out = poses[:, swap].copy()
    out[..., 1:] *= -1
    return out


def _log_gauss(x, means, covs):
    """(N, K) log N(x | mu_k, Sigma_k)."""
    dim = x.shape[1]
    out = np.empty((len(x), len(means)))
    for k, (mu, cov) in enumerate(zip(means, covs)):
        chol = np.linalg.cholesky(cov)
        z = np.linalg.solve(chol, (x - mu).T).T
        out[:, k] = -0.5 * (z ** 2).sum(1) - np.log(np.diag(chol)).sum() - 0.5 * dim * np.log(2 * np.pi)
    return out


def fit_gmm(x: np.ndarray, components: int, rng: np.random.Generator, iterations: int = 100, tol: float = 1e-5):
    """EM for a full-covariance Gaussian mixture: (weights (K,), means (K, D), covariances (K, D, D))."""
    n, dim = x.shape
    ridge = COVARIANCE_RIDGE * np.eye(dim)
    # k-means++ seeding
    centres = [x[rng.integers(n)]]
    for _ in range(1, components):
        d2 = np.min([((x - c) ** 2).sum(1) for c in centres], axis=0)
        centres.append(x[rng.choice(n, p=d2 / d2.sum())])
    means = np.array(centres)
    assign = np.argmin(((x[:, None] - means[None]) ** 2).sum(-1), axis=1)
    resp = np.eye(components)[assign]
    previous = -np.inf
    for _ in range(iterations):
        counts = resp.sum(0) + 1e-9
        weights = counts / n
        means = (resp.T @ x) / counts[:, None]
        covs = np.stack([((resp[:, k, None] * (x - means[k])).T @ (x - means[k])) / counts[k] + ridge
                         for k in range(components)])
        log_p = _log_gauss(x, means, covs) + np.log(weights)
        top = log_p.max(1, keepdims=True)
        log_norm = top[:, 0] + np.log(np.exp(log_p - top).sum(1))
        resp = np.exp(log_p - log_norm[:, None])
        ll = log_norm.mean()
        if ll - previous < tol:
            break
        previous = ll
    return weights, means, covs - ridge


def mean_log_likelihood(x, weights, means, covs) -> float:
    log_p = _log_gauss(x, means, covs + COVARIANCE_RIDGE * np.eye(x.shape[1])) + np.log(weights)
    top = log_p.max(1, keepdims=True)
    return float((top[:, 0] + np.log(np.exp(log_p - top).sum(1))).mean())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.prior.gmm", description=__doc__.splitlines()[0])
    parser.add_argument("--corpus", required=True, help="prepared corpus directory (per-clip npz with poses)")
    parser.add_argument("--out", default=str(DEFAULT_PRIOR_FILE), help="output npz (default: %(default)s)")
    parser.add_argument("--components", type=int, default=8)
    parser.add_argument("--split", default="train")
    parser.add_argument("--eval-split", default="val")
    parser.add_argument("--fps", type=float, default=10.0, help="frames per second kept from each clip")
    parser.add_argument("--no-mirror", action="store_true", help="do not add left/right mirrored poses")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    corpus = Path(args.corpus)
    if not corpus.is_dir():
        print(f"error: corpus not found: {corpus}", file=sys.stderr)
        return 1
    files = clip_files(corpus, args.split)
    poses = load_poses(files, args.fps)
    if not args.no_mirror:
        poses = np.concatenate([poses, mirror_poses(poses)])
    x = poses[:, BODY_JOINTS].reshape(len(poses), -1)
    rng = np.random.default_rng(args.seed)
    weights, means, covs = fit_gmm(x, args.components, rng)
    report = {"clips": len(files), "frames": int(len(x)), "components": args.components,
              "mirror": not args.no_mirror, "train_mean_log_likelihood": mean_log_likelihood(x, weights, means, covs)}
    held = clip_files(corpus, args.eval_split) if (corpus / "splits.json").exists() else []
    if held:
        xv = load_poses(held, args.fps)[:, BODY_JOINTS].reshape(-1, x.shape[1])
        single = fit_gmm(x, 1, rng)
        report.update({"eval_split": args.eval_split, "eval_frames": int(len(xv)),
                       "eval_mean_log_likelihood": mean_log_likelihood(xv, weights, means, covs),
                       "eval_mean_log_likelihood_single_gaussian": mean_log_likelihood(xv, *single)})
    prior = GaussianPosePrior(means, covs, weights, BODY_JOINTS, name="pose_gmm", notice=CMU_NOTICE,
                              source=f"{corpus} split {args.split}: {len(files)} clips, {len(x)} frames "
                                     f"(mirrored: {not args.no_mirror}), {args.components} components")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    prior.save(out, joint_names=[SMPL_JOINT_NAMES[j] for j in BODY_JOINTS])
    print(json.dumps(report, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
