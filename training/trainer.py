"""The trainer: one run in a directory, checkpointed and resumable bit for bit (see
``training/train.py`` for the command line)."""

from __future__ import annotations

import csv
import json
import os
import random
import time
from pathlib import Path

import numpy as np
import torch

from noisetail_addon.core.body import load_body
from noisetail_addon.core.layouts import load_layout
from training.configs import TrainConfig
from training.losses import landmark_loss
from training.models import ModelSpec, build_model, gflops, model_config
from training.sources import source_factory
from training.validation import ValSet, evaluate_val, flat_landmarks, load_val_set

LAST = "last.pt"
BEST = "best.pt"
TRAIN_LOG = "train_log.csv"
VAL_LOG = "val_log.csv"
CURVES = "curves.png"
SUMMARY = "summary.json"
# Until the canonical "cmu41" layout ships, the anatomical-site version (its name is also cmu41) stands in.
LAYOUT_FALLBACKS = {"cmu41": "cmu41_anatomical"}


def resolve_layout(name: str, body):
    try:
        return load_layout(name, body)
    except Exception:
        if name not in LAYOUT_FALLBACKS:
            raise
        return load_layout(LAYOUT_FALLBACKS[name], body)


def batch_inputs(net, batch, channels_last: bool = False) -> tuple:
    """The network's inputs from a ``SynthBatch``: the depth views (UNet) or the normalized cloud
    and its mask (point models)."""
    if not getattr(net, "needs_depth", True):
        from training.models.points import points_from_batch

        return points_from_batch(batch)
    depth = batch.depth
    if channels_last:
        depth = depth.contiguous(memory_format=torch.channels_last)
    return (depth,)


def autocast(device, amp: str):
    device_type = torch.device(device).type
    return torch.autocast(device_type=device_type, dtype=torch.bfloat16, enabled=amp == "bf16")


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def rng_states() -> dict:
    states = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_rng_states(states: dict) -> None:
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


class Trainer:
    """One training run in ``out``; ``run()`` trains until the config's steps (or time) are done."""

    def __init__(self, cfg: TrainConfig, out: str | Path, resume: bool = False, progress: bool = True,
                 val_set: ValSet | None = None):
        self.cfg, self.out, self.progress = cfg, Path(out), progress
        self.distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
        self.rank, self.world = 0, 1
        device = pick_device(cfg.device)
        if self.distributed:
            import torch.distributed as dist

            if not dist.is_initialized():
                dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
            self.rank, self.world = dist.get_rank(), dist.get_world_size()
            if device.type == "cuda":
                device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
                torch.cuda.set_device(device)
        self.device = device
        self.is_main = self.rank == 0
        if cfg.threads and device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        if device.type == "cuda":
            torch.backends.cudnn.benchmark = True
            torch.backends.cuda.matmul.allow_tf32 = True
            torch.backends.cudnn.allow_tf32 = True
        seed_everything(cfg.seed + 1000 * self.rank)

        self.body = load_body(cfg.body)
        self.layout = resolve_layout(cfg.layout, self.body)
        mcfg = model_config(cfg.model)
        self.spec = ModelSpec(mcfg, self.layout.landmark_labels, self.layout.num_markers, self.layout.name)
        self.net = build_model(self.spec).to(device)
        if cfg.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        self.model = self.net
        if self.distributed:
            from torch.nn.parallel import DistributedDataParallel

            self.model = DistributedDataParallel(self.net, device_ids=[device.index] if device.type == "cuda" else None)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        self.bmse = None  # Balanced MSE's learnable noise scale, only when the loss uses it
        if cfg.loss.bmse_weight > 0:
            from training.balance.bmse import BalancedMSE

            self.bmse = BalancedMSE(cfg.loss.bmse_init_sigma, cfg.loss.bmse_landmarks).to(device)
            self.optimizer.add_param_group({"params": list(self.bmse.parameters()), "lr": cfg.loss.bmse_sigma_lr})
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma)
        self.source = source_factory(cfg.source.kind)(cfg, self.body, self.layout, device, cfg.seed + 1000 * self.rank)
        self.step = 0
        self.samples_seen = 0  # global (all ranks)
        self.epoch = 0
        self.best = {"rmse3": float("inf"), "step": -1}
        self.history: list[dict] = []
        self.val_history: list[dict] = []
        self.elapsed_before = 0.0  # wall seconds of earlier (resumed-from) sessions
        self.cpu_before = 0.0  # process CPU seconds (all threads) of earlier sessions
        self.snapshots_taken: list[float] = []  # cfg.snapshot_cpu_s entries already written
        self.timing = {"synth_s": 0.0, "net_s": 0.0, "steps": 0}
        if self.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        self.val_set = val_set
        if self.val_set is None and self.is_main:
            self.val_set = load_val_set(cfg, self.body, self.layout, mcfg)
        self.tb = None
        if resume and (self.out / LAST).exists():
            self.load(self.out / LAST)

    # -------------------------------------------------------------------------- checkpointing
    def state(self) -> dict:
        states = {"rng": rng_states(), "source": self.source.state_dict()}
        if self.distributed:
            import torch.distributed as dist

            gathered = [None] * self.world
            dist.all_gather_object(gathered, states)
            per_rank = gathered
        else:
            per_rank = [states]
        return {
            "format": "noisetail-checkpoint-1", "config": self.cfg.to_dict(), "model_spec": self.spec.to_dict(),
            "model": self.net.state_dict(), "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(), "ranks": per_rank, "world_size": self.world,
            "step": self.step, "samples_seen": self.samples_seen, "epoch": self.epoch, "best": dict(self.best),
            "history": self.history, "val_history": self.val_history, "timing": dict(self.timing),
            "elapsed_s": self.elapsed(), "cpu_s": self.cpu_elapsed(), "snapshots_taken": list(self.snapshots_taken),
            "summary": self.summary(),
            **({"bmse": self.bmse.state_dict()} if self.bmse is not None else {}),
        }

    def save(self, path: Path, state: dict | None = None) -> None:
        state = state if state is not None else self.state()
        if not self.is_main:
            return
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, path)

    def load(self, path: Path) -> None:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=False)
        self.net.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        if self.bmse is not None:
            self.bmse.load_state_dict(ckpt["bmse"])
        ranks = ckpt["ranks"]
        mine = ranks[self.rank] if self.rank < len(ranks) else None
        if mine is not None:
            set_rng_states(mine["rng"])
            self.source.load_state_dict(mine["source"])
        self.step, self.samples_seen, self.epoch = ckpt["step"], ckpt["samples_seen"], ckpt["epoch"]
        self.best, self.history, self.val_history = ckpt["best"], ckpt["history"], ckpt["val_history"]
        self.timing = ckpt.get("timing", self.timing)
        self.elapsed_before = ckpt.get("elapsed_s", 0.0)
        self.cpu_before = ckpt.get("cpu_s", 0.0)
        self.snapshots_taken = list(ckpt.get("snapshots_taken", []))

    def elapsed(self) -> float:
        return self.elapsed_before + (time.perf_counter() - self._started if hasattr(self, "_started") else 0.0)

    def _due_snapshot(self) -> float | None:
        cpu = self.cpu_elapsed()
        for point in sorted(float(p) for p in self.cfg.snapshot_cpu_s):
            if point <= cpu and point not in self.snapshots_taken:
                return point
        return None

    def cpu_elapsed(self) -> float:
        """CPU seconds this run has used (all threads, over resumes): the budget that does not
        depend on how busy the machine is (wall time on shared cores does)."""
        return self.cpu_before + (time.process_time() - self._cpu_started if hasattr(self, "_cpu_started") else 0.0)

    # ------------------------------------------------------------------------------ training
    def train_step(self) -> dict:
        cfg, dev = self.cfg, self.device
        t0 = time.perf_counter()
        batch = self.source.sample(cfg.batch_size)
        batch = batch.to(dev) if batch.depth.device != dev else batch
        inputs = batch_inputs(self.net, batch, cfg.channels_last)
        self._sync()
        t1 = time.perf_counter()
        self.model.train()
        with autocast(dev, cfg.amp):
            out = self.model(*inputs)
        loss, parts = landmark_loss(out, batch, cfg.loss, self.bmse)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self._average_loss_gradients()
        self.optimizer.step()
        self._sync()
        t2 = time.perf_counter()
        self.step += 1
        self.samples_seen += cfg.batch_size * self.world
        self.timing["synth_s"] += t1 - t0
        self.timing["net_s"] += t2 - t1
        self.timing["steps"] += 1
        epoch = self.samples_seen // cfg.epoch_samples
        while self.epoch < epoch:  # the schedule counts epochs of samples
            self.epoch += 1
            self.scheduler.step()
        return {"loss": float(loss.detach()), **parts, "synth_ms": 1e3 * (t1 - t0), "net_ms": 1e3 * (t2 - t1)}

    def _average_loss_gradients(self) -> None:
        """DDP averages the network's gradients; the loss' own parameters (BMSE's sigma_n) by hand."""
        if not self.distributed or self.bmse is None:
            return
        import torch.distributed as dist

        for param in self.bmse.parameters():
            if param.grad is not None:
                dist.all_reduce(param.grad, op=dist.ReduceOp.SUM)
                param.grad /= self.world

    def _sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def sync_buffers(self) -> None:
        """Average the batch-norm statistics over ranks (DDP keeps gradients in step, not buffers)."""
        if not self.distributed:
            return
        import torch.distributed as dist

        for buffer in self.net.buffers():
            if buffer.dtype.is_floating_point:
                dist.all_reduce(buffer, op=dist.ReduceOp.SUM)
                buffer /= self.world

    def done(self) -> bool:
        if self.step >= self.cfg.total_steps:
            return True
        if self.cfg.max_cpu_s is not None and self.cpu_elapsed() >= self.cfg.max_cpu_s:
            return True
        return self.cfg.max_time_s is not None and self.elapsed() >= self.cfg.max_time_s

    def run(self) -> dict:
        cfg = self.cfg
        self._started = time.perf_counter()
        self._cpu_started = time.process_time()
        val_every = cfg.val.every_samples or cfg.epoch_samples
        next_val = (self.samples_seen // val_every + 1) * val_every
        bar = None
        if self.progress and self.is_main:
            from tqdm import tqdm

            bar = tqdm(total=cfg.total_steps, initial=self.step, desc=cfg.name, unit="step", dynamic_ncols=True)
        self._open_tensorboard()
        window: list[dict] = []
        while not self.done():
            row = self.train_step()
            window.append(row)
            if bar is not None:
                bar.update(1)
            if self.step % cfg.log_every == 0 or self.done():
                self._log_train(window, bar)
                window = []
            validate = self.samples_seen >= next_val or self.done()
            if validate:
                while next_val <= self.samples_seen:
                    next_val += val_every
                self.validate()
            snapshot = self._due_snapshot()
            if snapshot is not None:  # a budget point of a comparison: validated and kept as it is now
                if not validate:
                    self.validate()
                self.snapshots_taken.append(snapshot)
                self.save(self.out / snapshot_name(snapshot))
            if validate or self.step % cfg.checkpoint_every == 0 or self.done():
                self.sync_buffers()
                self.save(self.out / LAST)
        if bar is not None:
            bar.close()
        if self.is_main:
            if cfg.plots:
                self.write_curves()
            (self.out / SUMMARY).write_text(json.dumps(self.summary(), indent=1) + "\n")
        if self.tb is not None:
            self.tb.close()
        return self.summary()

    def _log_train(self, window: list[dict], bar) -> None:
        if not window or not self.is_main:
            return
        mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
        row = {"step": self.step, "samples": self.samples_seen, "epoch": self.epoch,
               "lr": self.optimizer.param_groups[0]["lr"], "elapsed_s": round(self.elapsed(), 2),
               "cpu_s": round(self.cpu_elapsed(), 2), **mean}
        self.history.append(row)
        _append_csv(self.out / TRAIN_LOG, row)
        if self.tb is not None:
            for key in ("loss", "js", "welsch", "rmse_norm", "lr"):
                self.tb.add_scalar(f"train/{key}", row[key], self.samples_seen)
        if bar is not None:
            bar.set_postfix(loss=f"{mean['loss']:.3f}", rmse_n=f"{mean['rmse_norm']:.4f}",
                            best=f"{self.best['rmse3']:.1f}")

    def validate(self) -> dict | None:
        """Rank 0 evaluates the fixed validation set; a new best rmse3 writes ``best.pt`` (the
        checkpoint gathers every rank's generator states, so all ranks take part in that)."""
        self.sync_buffers()
        metrics, improved = None, False
        if self.is_main:
            metrics, pred_norm = evaluate_val(self.net, self.val_set, self.device, self.spec.num_markers,
                                              self.cfg.val.batch_size, with_predictions=True)
            row = {"step": self.step, "samples": self.samples_seen, "epoch": self.epoch,
                   "elapsed_s": round(self.elapsed(), 2), "cpu_s": round(self.cpu_elapsed(), 2)}
            for group, values in metrics.items():
                for key in ("rmse_mm", "jpe_mm", "pck1", "pck3", "pck7", "rmse3"):
                    row[f"{group}_{key}"] = values[key]
            flat = flat_landmarks(pred_norm, self.spec.landmark_labels)
            if flat:  # a dead channel never recovers: say so now, not after two hours
                from tqdm import tqdm

                tqdm.write(f"warning: step {self.step}: {len(flat)} landmark(s) predicted at one fixed point "
                           f"(dead heatmap channels): {', '.join(flat)}")
            self.val_history.append(row)
            _append_csv(self.out / VAL_LOG, row)
            if self.tb is not None:
                for key, value in row.items():
                    if key.startswith(("all_", "markers_", "joints_")):
                        self.tb.add_scalar(f"val/{key}", value, self.samples_seen)
            score = metrics["all"]["rmse3"]
            improved = score < self.best["rmse3"]
            if improved:
                self.best = {"rmse3": score, "step": self.step, "samples": self.samples_seen, "metrics": metrics}
        if self.distributed:
            import torch.distributed as dist

            flag = [improved]
            dist.broadcast_object_list(flag, src=0)
            improved = flag[0]
        if improved:
            self.save(self.out / BEST)
        return metrics

    def _barrier(self):
        if self.distributed:
            import torch.distributed as dist

            dist.barrier()

    def _open_tensorboard(self):
        if not self.is_main or self.tb is not None:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except Exception:  # tensorboard not installed: CSV and PNG only
            return
        self.tb = SummaryWriter(str(self.out / "tensorboard"))

    def summary(self) -> dict:
        from training.export import machine_description

        steps = max(self.timing["steps"], 1)
        return {
            "config": self.cfg.name, "model": self.spec.config.to_dict(), "layout": self.spec.layout,
            "gflop": gflops(self.spec.config, self.spec.num_landmarks), "steps": self.step,
            "samples_seen": self.samples_seen, "epochs": self.samples_seen / self.cfg.epoch_samples, "epoch_samples": self.cfg.epoch_samples,
            "wall_time_s": round(self.elapsed(), 1), "cpu_time_s": round(self.cpu_elapsed(), 1), "machine": machine_description(), "world_size": self.world,
            "amp": self.cfg.amp, "corpus": self.cfg.source.corpus, "preset": self.cfg.source.preset,
            "synth_ms_per_step": 1e3 * self.timing["synth_s"] / steps, "net_ms_per_step": 1e3 * self.timing["net_s"] / steps,
            "val_set": self.val_set.name if self.val_set is not None else None,
            "best": {k: v for k, v in self.best.items()},
            "last_val": self.val_history[-1] if self.val_history else None,
        }

    def write_curves(self) -> Path | None:
        return write_curves(self.out / CURVES, self.history, self.val_history, self.cfg.name)


def snapshot_name(cpu_s: float) -> str:
    """The checkpoint kept at a CPU budget point: ``cpu_30min.pt``."""
    return f"cpu_{cpu_s / 60:g}min.pt"


def read_val_log(run_dir: str | Path) -> list[dict]:
    """The rows of a run's ``val_log.csv`` (strings, as written); empty where the run has none."""
    path = Path(run_dir) / VAL_LOG
    if not path.exists():
        return []
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def _append_csv(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def write_curves(path: Path, history: list[dict], val_history: list[dict], title: str) -> Path | None:
    if not history:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    samples = [h["samples"] for h in history]
    axes[0].plot(samples, [h["loss"] for h in history], label="loss")
    axes[0].plot(samples, [h["js"] for h in history], label="JS (sum over landmarks)")
    axes[0].plot(samples, [h["welsch"] for h in history], label="Welsch (sum)")
    axes[0].set_xlabel("samples"), axes[0].set_title("training loss"), axes[0].legend(), axes[0].set_yscale("log")
    axes[1].plot(samples, [h["rmse_norm"] for h in history])
    axes[1].set_xlabel("samples"), axes[1].set_title("train RMSE (normalized units)"), axes[1].set_yscale("log")
    if val_history:
        vs = [v["samples"] for v in val_history]
        for group in ("all", "markers", "joints"):
            if f"{group}_rmse_mm" in val_history[0]:
                axes[2].plot(vs, [v[f"{group}_rmse_mm"] for v in val_history], marker="o", label=f"{group} RMSE mm")
        axes[2].plot(vs, [v["all_rmse3"] for v in val_history], marker="x", label="all rmse3")
        axes[2].set_xlabel("samples"), axes[2].set_title("validation"), axes[2].legend(), axes[2].set_yscale("log")
    from matplotlib.ticker import FormatStrFormatter, LogLocator

    for ax in axes:  # plain tick labels: log axes' default mathtext labels cost seconds to lay out
        if ax.get_yscale() == "log":
            ax.yaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
            ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
            ax.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


