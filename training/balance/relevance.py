"""Relevance of a pose: how badly the VAE pose prior reconstructs it (the paper's rho).

    python -m training.balance relevance --corpus DIR --prior CKPT --out relevance.npz [--split train]
        [--fps F | --config cpu_default] [--sigma S | --sigma-from TRAIN_REL.npz] [--no-plots]

The prior (``training.prior.rvposer``, a VAE over the 21 body-joint rotations) is trained on the
corpus, so it reconstructs common poses well and rare ones badly. Per frame:

    epsilon = RMSE_joints( J(theta), J(decode(encode_mean(theta))) ) / diag(bbox(J(theta)))
    rho     = min(1 + exp(epsilon / sigma), RHO_MAX)

``J`` = the 24 joint positions of the body pose (``joints_from_body_pose``: root identity, zero
translation, mean shape), so epsilon compares *where the joints end up*, not angles (a wrong
twist of the forearm about itself costs nothing, a wrong hip flexion a lot), and dividing by the
bounding-box diagonal makes it unitless and independent of body size.

``sigma`` (the scale of epsilon) is the mean of epsilon over the split being processed (the
training split). That makes rho independent of the prior's absolute accuracy: a frame reconstructed
as well as the average one gets rho = 1 + e ~ 3.7, and every further mean-error of reconstruction
multiplies its weight by e. (The standard deviation, the other natural scale, is not offset-free:
rho's typical value would then be exp(mean / std), which swings from ~e to the clamp with the
prior's quality, e.g. ~exp(11) for an untrained one.) ``--sigma`` sets it, ``--sigma-from`` reuses
another table's (a val/test table on the training scale; the ranking, hence the tail benchmark,
does not depend on sigma). The loss is ``rho * (...)`` and Adam is invariant to the loss' overall
scale, so only ratios of rho matter.

``RHO_MAX`` caps the weight of a single outlier (a retargeting glitch the VAE cannot reproduce
would otherwise own its batch); see the constant.

Output ``relevance.npz`` (``RelevanceTable``): ``files`` (C,) clip files relative to the corpus,
``clip`` (N,) index into ``files``, ``frame`` (N,) frame index within the clip, ``epsilon``, ``rho``
(N,), ``latent`` (N, D) the prior's posterior means (the tail anchors' latents come from here),
``sigma``, ``rho_max`` and a JSON ``meta`` (corpus, split, fps, prior, statistics). Frames are the
split's ``MotionSource`` frames at the same ``fps`` subsampling as training (``--config`` reads
``source.fps`` from a training config; cpu_default keeps every frame). Beside it, unless
``--no-plots``: ``<out>_hist.png`` (histogram of rho, the anchor threshold marked) and
``<out>_sheet.png`` (the 12 highest- and 12 lowest-rho poses, at least a second apart within a
clip, each as the pose and its VAE reconstruction).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from noisetail_addon.core.fit.prior import BODY_JOINTS
from training.synth.motion import MotionSource

# The largest loss weight of one frame. With sigma = mean epsilon a typical frame has rho = 1 + e
# ~ 3.7; 200 is reached at ~5.3 mean errors (ln 199). On the CMU training split that is 13 of
# 52,471 frames (0.025 %, high kicks of the iclone 05_xx dances): each would otherwise weigh up to
# e^15 typical frames. The training source keeps tail anchors (rho > mean + 2 std ~ 11) out anyway,
# so the clamp bounds what a single sample can weigh wherever anchors or generated poses take part.
RHO_MAX = 200.0
# Frames per prior forward pass (memory only; the result does not depend on it).
CHUNK_FRAMES = 4096
SHEET_POSES = 12  # highest and lowest each, in the contact sheet
# Poses shown from one clip are at least this many frames apart (1 s at 30 fps): the rarest frames
# come in runs of near-identical neighbours (one kick), twelve of which would show one pose.
SHEET_MIN_GAP_FRAMES = 30
SHEET_COLUMNS = 4
SHEET_PANEL = 110  # pixels per panel
HISTOGRAM_BINS = 100
RELEVANCE_FORMAT = "noisetail-relevance-1"


def relevance_from_error(epsilon, sigma: float, rho_max: float = RHO_MAX):
    """rho = min(1 + exp(epsilon / sigma), rho_max), for numpy arrays or torch tensors."""
    if sigma <= 0:
        raise ValueError(f"relevance scale sigma must be positive, got {sigma}")
    if isinstance(epsilon, torch.Tensor):
        return torch.clamp(1.0 + torch.exp(epsilon / sigma), max=rho_max)
    epsilon = np.asarray(epsilon, dtype=np.float64)
    with np.errstate(over="ignore"):  # exp overflows to inf for absurd errors: clamped below
        return np.minimum(1.0 + np.exp(epsilon / sigma), rho_max)


def full_body_pose(poses) -> torch.Tensor:
    """(B, 24, 3) SMPL axis-angles -> (B, 21, 3) the prior's body joints (1..21)."""
    return torch.as_tensor(np.asarray(poses), dtype=torch.float32)[:, BODY_JOINTS]


@dataclass
class Reconstruction:
    epsilon: torch.Tensor  # (B,) joint RMSE / bounding-box diagonal
    latent: torch.Tensor  # (B, D) posterior means
    body_pose: torch.Tensor  # (B, 21, 3) the VAE's reconstruction


@torch.no_grad()
def reconstruction_error(prior, body_pose: torch.Tensor, body) -> Reconstruction:
    """epsilon of body poses (B, 21, 3) under ``prior`` (an ``RVPoser``), through joint positions."""
    from training.prior.rvposer import joints_from_body_pose

    body_pose = body_pose.float()
    latent = prior.encode_mean(body_pose)
    recon = prior.decode(latent).reshape(body_pose.shape)
    joints = joints_from_body_pose(body_pose, body)
    joints_recon = joints_from_body_pose(recon, body)
    rmse = (joints - joints_recon).pow(2).sum(-1).mean(-1).sqrt()
    diagonal = (joints.amax(1) - joints.amin(1)).norm(dim=-1)
    return Reconstruction(rmse / diagonal, latent, recon)


@dataclass
class RelevanceTable:
    """Per-frame epsilon, rho and latent of one corpus split (the module text lists the fields)."""

    files: np.ndarray
    clip: np.ndarray
    frame: np.ndarray
    epsilon: np.ndarray
    rho: np.ndarray
    latent: np.ndarray
    sigma: float
    rho_max: float = RHO_MAX
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.rho)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, files=np.asarray(self.files, dtype=str), clip=self.clip.astype(np.int32),
                            frame=self.frame.astype(np.int32), epsilon=self.epsilon.astype(np.float32),
                            rho=self.rho.astype(np.float32), latent=self.latent.astype(np.float32),
                            sigma=np.float64(self.sigma), rho_max=np.float64(self.rho_max),
                            meta=np.array(json.dumps({"format": RELEVANCE_FORMAT, **self.meta})))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "RelevanceTable":
        with np.load(path, allow_pickle=False) as data:
            return cls(files=data["files"].astype(str), clip=data["clip"], frame=data["frame"],
                       epsilon=data["epsilon"], rho=data["rho"], latent=data["latent"], sigma=float(data["sigma"]),
                       rho_max=float(data["rho_max"]), meta=json.loads(str(data["meta"])))

    def lookup(self, files, clip_of_frame: np.ndarray, frame_in_clip: np.ndarray) -> np.ndarray:
        """Table row of each frame given by (``files[clip_of_frame]``, ``frame_in_clip``): the same
        frame, or the nearest frame of the same clip that the table holds (a table computed at a
        lower fps than the frames asked for; neighbouring frames are near duplicates). Raises for a
        clip the table does not cover."""
        row_of_file = {str(f): i for i, f in enumerate(self.files)}
        rows = np.empty(len(clip_of_frame), dtype=np.int64)
        for clip in np.unique(clip_of_frame):
            name = str(files[clip])
            if name not in row_of_file:
                raise KeyError(f"relevance table ({self.meta.get('split')}) has no frames of clip '{name}'")
            table_rows = np.flatnonzero(self.clip == row_of_file[name])
            table_rows = table_rows[np.argsort(self.frame[table_rows], kind="stable")]
            table_frames = self.frame[table_rows]
            asked = np.flatnonzero(clip_of_frame == clip)
            wanted = frame_in_clip[asked]
            after = np.searchsorted(table_frames, wanted)
            lower = np.clip(after - 1, 0, len(table_frames) - 1)
            upper = np.clip(after, 0, len(table_frames) - 1)
            nearer_lower = np.abs(wanted - table_frames[lower]) <= np.abs(table_frames[upper] - wanted)
            rows[asked] = table_rows[np.where(nearer_lower, lower, upper)]
        return rows

    def statistics(self) -> dict:
        from training.balance.anchors import DEFAULT_ANCHOR_K, anchor_threshold

        threshold = anchor_threshold(self.rho, DEFAULT_ANCHOR_K)
        pct = lambda a, q: float(np.percentile(a, q))  # noqa: E731
        return {
            "frames": int(len(self)), "clips": int(len(self.files)), "sigma": float(self.sigma),
            "epsilon": {"mean": float(self.epsilon.mean()), "std": float(self.epsilon.std()),
                        "p50": pct(self.epsilon, 50), "p99": pct(self.epsilon, 99), "max": float(self.epsilon.max())},
            "rho": {"mean": float(self.rho.mean()), "std": float(self.rho.std()), "min": float(self.rho.min()),
                    "p50": pct(self.rho, 50), "p99": pct(self.rho, 99), "max": float(self.rho.max()),
                    "clamped": int((self.rho >= self.rho_max).sum())},
            "anchors": {"k": DEFAULT_ANCHOR_K, "threshold": float(threshold),
                        "count": int((self.rho > threshold).sum()),
                        "share": float((self.rho > threshold).mean())},
        }


def compute_relevance(corpus, prior, split: str | None = "train", fps: float | None = None,
                      sigma: float | None = None, body=None, prior_path: str | None = None) -> RelevanceTable:
    """The relevance table of a corpus split (``prior``: an ``RVPoser`` or a checkpoint path)."""
    from noisetail_addon.core.body import load_body
    from training.prior.rvposer import load_rvposer

    if isinstance(prior, (str, Path)):
        prior_path = str(prior)
        prior = load_rvposer(prior)
    prior.eval()
    body = body if body is not None else load_body(None)
    motion = MotionSource(corpus, split=split, fps=fps)
    eps, latents = [], []
    for start in range(0, len(motion), CHUNK_FRAMES):
        rec = reconstruction_error(prior, full_body_pose(motion.poses[start:start + CHUNK_FRAMES]), body)
        eps.append(rec.epsilon.numpy())
        latents.append(rec.latent.numpy())
    epsilon = np.concatenate(eps).astype(np.float64)
    if sigma is None:
        sigma = float(epsilon.mean())
    table = RelevanceTable(files=np.asarray(motion.files, dtype=str), clip=motion.clip_of_frame.copy(),
                           frame=motion.frame_in_clip.copy(), epsilon=epsilon.astype(np.float32),
                           rho=relevance_from_error(epsilon, sigma).astype(np.float32),
                           latent=np.concatenate(latents).astype(np.float32), sigma=float(sigma),
                           meta={"corpus": str(Path(corpus).resolve()), "split": split, "fps": fps,
                                 "prior": prior_path})
    table.meta["statistics"] = table.statistics()
    return table


# ------------------------------------------------------------------------------------ pictures
def write_histogram(table: RelevanceTable, path: str | Path, k: float | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from training.balance.anchors import DEFAULT_ANCHOR_K, anchor_threshold

    k = DEFAULT_ANCHOR_K if k is None else k
    threshold = anchor_threshold(table.rho, k)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    axes[0].hist(table.rho, bins=HISTOGRAM_BINS, color="tab:blue")
    axes[0].axvline(threshold, color="tab:red", ls="--",
                    label=f"anchors: rho > mean + {k:g} std = {threshold:.1f} ({int((table.rho > threshold).sum())} frames)")
    axes[0].set_yscale("log"), axes[0].set_xlabel("rho = min(1 + exp(eps / sigma), rho_max)")
    axes[0].set_ylabel("frames"), axes[0].legend(fontsize=8)
    axes[1].hist(table.epsilon, bins=HISTOGRAM_BINS, color="tab:gray")
    axes[1].set_yscale("log"), axes[1].set_xlabel("eps = joint RMSE / bbox diagonal")
    split = table.meta.get("split")
    fig.suptitle(f"relevance of {len(table)} frames ({split} split), sigma = {table.sigma:.4f}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


def write_extremes_sheet(table: RelevanceTable, corpus, prior, path: str | Path, body=None,
                         count: int = SHEET_POSES, fps: float | None = None) -> Path:
    """Contact sheet: the ``count`` highest-rho poses, then the ``count`` lowest, each tile the pose
    (left) and its VAE reconstruction (right), with rank, rho, epsilon, clip and frame."""
    from noisetail_addon.core.body import load_body
    from noisetail_addon.core.preview import write_png
    from training.data.contact_sheet import ClipView, render_sheet

    body = body if body is not None else load_body(None)
    motion = MotionSource(corpus, split=table.meta.get("split"), fps=fps if fps is not None else table.meta.get("fps"))
    order = np.argsort(table.epsilon, kind="stable")  # rho's order, without the clamp's ties
    picked = ([("HIGH", r) for r in spaced_rows(table, order[::-1], count)]
              + [("LOW", r) for r in spaced_rows(table, order, count)])
    index_of = {(motion.files[c], int(f)): i for i, (c, f) in enumerate(zip(motion.clip_of_frame, motion.frame_in_clip))}
    views = []
    for rank, (kind, row) in enumerate(picked):
        source_index = index_of[(str(table.files[table.clip[row]]), int(table.frame[row]))]
        pose = motion.poses[source_index]
        rec = reconstruction_error(prior, full_body_pose(pose[None]), body)
        recon = pose.copy()
        recon[BODY_JOINTS] = rec.body_pose[0].numpy()
        trans = np.repeat(motion.trans[source_index][None], 2, axis=0)
        clip_name = Path(str(table.files[table.clip[row]])).stem[:24]
        title = f"{kind} {rank % count + 1} RHO {table.rho[row]:.1f} E {table.epsilon[row]:.3f} {clip_name} F{table.frame[row]}"
        views.append(ClipView(title, np.stack([pose, recon]), trans))
    image = render_sheet(body, views, panel_size=SHEET_PANEL, columns=SHEET_COLUMNS, fractions=(0.0, 1.0),
                         side_view=False)
    write_png(path, image)
    return Path(path)


def spaced_rows(table: RelevanceTable, order: np.ndarray, count: int,
                min_gap: int = SHEET_MIN_GAP_FRAMES) -> list[int]:
    """The first ``count`` rows of ``order`` at least ``min_gap`` frames from any row already taken
    of the same clip."""
    taken: list[int] = []
    for row in order:
        clip, frame = table.clip[row], table.frame[row]
        if all(table.clip[t] != clip or abs(int(table.frame[t]) - int(frame)) >= min_gap for t in taken):
            taken.append(int(row))
            if len(taken) == count:
                break
    return taken


def output_paths(out: str | Path) -> tuple[Path, Path]:
    """The histogram and contact-sheet files written beside a relevance table."""
    out = Path(out)
    stem = out.with_suffix("")
    return Path(f"{stem}_hist.png"), Path(f"{stem}_sheet.png")
