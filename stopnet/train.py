"""Train StopNet (or a baseline) on simulated crowds, ETH/UCY, WOMD or AV2 scenes.

    python -m stopnet.train --preset small --variant TO --data sim:DIR --out RUN_DIR
    torchrun --nproc_per_node 2 -m stopnet.train ...      # data-parallel (DDP, gloo on CPU)

Adam (lr 4e-4), global batch 8, gradient-norm clip 0.1 (the paper's settings); ``--lr-schedule cosine``
decays the rate to ``COSINE_FLOOR`` of it over ``--schedule-steps`` (default ``--steps``) after
``--warmup-steps`` of linear warm-up (the rate is a function of the step, so a resume continues it
exactly, and a run stopped early with a smaller ``--steps`` continues on the same schedule). ``--precision auto`` (the
default) trains under bf16 autocast only where this CPU's bf16 is native and measured fast
(``stopnet.fast.hardware.bf16_is_fast``: AMX / AVX512-BF16), in float32 elsewhere (AVX2 CPUs emulate
bf16 hundreds of times slower); the losses are float32 either way. Every
``--ckpt-every`` steps ``RUN_DIR/last.safetensors`` (+ .json) is written atomically with the model,
the optimizer state, the step and the RNG state; ``--resume`` continues from it exactly (batches are
a pure function of seed and step). A run directory that already holds a run is refused
without ``--resume`` (continue it) or ``--overwrite`` (replace it); a resume must repeat the options
that define the run (``--help`` of ``--resume`` lists them; a larger ``--steps`` continues a run) and
the checkpoint's meta records what was used: the first command line, each resume, the base
learning rate and its schedule. At the end the model is evaluated on the held-out split
(minADE/minFDE@6 next to constant velocity, occupancy CE) and ``RUN_DIR/model.safetensors`` (+ .json,
without optimizer state) records the metrics and how it was trained. ``--export NAME`` copies that
into ``stopnet/models/NAME.*`` so ``make_predictor("stopnet", model=NAME)`` loads it (NAME is a plain
name; an existing model is replaced only with ``--overwrite``). Every numeric option is checked when
parsed (an error naming the option, e.g. ``--clip`` must be > 0). ``--init-from CKPT`` starts a new run
from a checkpoint's weights and anchors (fine-tuning on other data; a fresh optimizer and schedule),
recorded in the meta as ``init_from``; a checkpoint may also start a run of a grown config (the history
embedding added, backbone stages appended: ``stopnet.model.growth``) that starts as the same function.

Equal wall-clock: ``--time-budget SECONDS`` stops the run at the first step at which its training
seconds (the optimizer steps, summed over every command that trained it: meta ``train_seconds_total``)
reach SECONDS, then ends as at ``--steps`` (checkpoint, held-out evaluation, model.safetensors), so
models of different cost per step can be given the same training time on the same machine.

Model selection: with ``--eval-every N`` the held-out split is scored every N steps (TensorBoard
``heldout/*``) and the best model so far, by held-out minADE@``--eval-k`` (occupancy CE for M_O), is
kept in ``RUN_DIR/best.safetensors`` (its meta names the step and the score); a resumed run reads
the score to beat from that file. The held-out split is never a test set (ETH/UCY: the other scenes'
val files), so selecting on it is the usual early stopping.

With P processes and ``--grad-accum G`` the global batch is split into P x G pieces, each with its
own BatchNorm statistics; so DDP on 2 processes matches 1 process with ``--grad-accum 2``.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import math
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from stopnet.checkpoint import Checkpoint, copy_checkpoint, load_checkpoint, read_header, save_checkpoint
from stopnet.cli import float_in, non_negative_int, plain_name, positive_float, positive_int, run_main, seed_int
from stopnet.errors import ConfigError
from stopnet.metrics import summarize_trajectory_errors, trajectory_errors
from stopnet.model.anchors import agent_frame_futures, fit_anchors
from stopnet.model.config import MODEL_PRESETS, VARIANTS, ModelConfig, model_preset
from stopnet.model.growth import grow_state, grows_into
from stopnet.model.losses import compute_losses, occupancy_loss, trajectory_agents
from stopnet.model.registry import build_model
from stopnet.scene import VX, VY, Scene, X, Y
from stopnet.train_data import Augmentation, TrainData, load_dataset, make_batch, sample_indices

log = logging.getLogger("stopnet.train")
MODELS_DIR = Path(__file__).parent / "models"
LR_SCHEDULES = ("constant", "cosine")
COSINE_FLOOR = 0.05  # the cosine schedule ends at this share of --lr
PRECISIONS = ("auto", "fp32", "bf16")


def learning_rate(step: int, base: float, schedule: str, total_steps: int, warmup_steps: int) -> float:
    """The learning rate of optimizer step ``step`` (0-based): linear warm-up, then constant or cosine."""
    if warmup_steps and step < warmup_steps:
        return base * (step + 1) / warmup_steps
    if schedule == "constant":
        return base
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return base * (COSINE_FLOOR + (1 - COSINE_FLOOR) * 0.5 * (1 + math.cos(math.pi * progress)))


def training_dtype(precision: str) -> torch.dtype | None:
    """bf16 (autocast) or None (float32) for ``--precision``; ConfigError for bf16 where it is emulated."""
    from stopnet.fast.hardware import bf16_is_fast, cpu_model

    if precision == "fp32":
        return None
    fast = bf16_is_fast()
    if precision == "bf16" and not fast:
        raise ConfigError(
            f"--precision bf16: this CPU ({cpu_model()}) has no fast native bf16 (no AMX / AVX512-BF16, or the "
            "probe measured bf16 GEMMs slower than float32): training would be emulated, hundreds of times "
            "slower. Use --precision auto (float32 here) or fp32"
        )
    return torch.bfloat16 if fast else None


# ---------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(model: nn.Module, scenes: list[Scene], cfg: ModelConfig, k: int = 6, batch_size: int = 8) -> dict:
    """Held-out metrics: model and constant-velocity minADE/minFDE@k (and MR), occupancy CE per cell.

    Agents scored: those that get trajectory losses (occupancy class, valid at t = 0, a valid future).
    """
    model.eval()
    T = cfg.data.future_times
    ade, fde, cv_ade, cv_fde, occ_ce = [], [], [], [], []
    for start in range(0, len(scenes), batch_size):
        chunk = scenes[start : start + batch_size]
        batch, target = make_batch(chunk, cfg.data, with_targets=cfg.predicts_occupancy)
        out = model(batch)
        if out.occupancy_logits is not None:
            C, Tn = out.occupancy_logits.shape[1:3]
            occ_ce.append(float(occupancy_loss(out.occupancy_logits, target)) / (C * Tn))
        sel = trajectory_agents(batch, cfg).numpy()
        for b, s in enumerate(chunk):
            a = sel[b, : s.num_agents]
            if not a.any():
                continue
            gt, gv = s.agent_future[a, :, :2], s.agent_future_valid[a]
            cur = s.agent_history[a, -1]
            cv = cur[:, None, [X, Y]] + cur[:, None, [VX, VY]] * np.asarray(T, np.float32)[None, :, None]
            e = trajectory_errors(cv[:, None], np.ones((cv.shape[0], 1)), gt, gv, k)
            cv_ade.append(e[0])
            cv_fde.append(e[1])
            if out.trajectories is not None:
                prob = torch.softmax(out.anchor_logits[b, : s.num_agents], -1).numpy()[a]
                e = trajectory_errors(out.trajectories[b, : s.num_agents].numpy()[a], prob, gt, gv, k)
                ade.append(e[0])
                fde.append(e[1])
    result: dict = {"eval_scenes": len(scenes), "k": k}
    if cv_ade:
        result["constant_velocity"] = summarize_trajectory_errors(np.concatenate(cv_ade), np.concatenate(cv_fde))
    if ade:
        result["model"] = summarize_trajectory_errors(np.concatenate(ade), np.concatenate(fde))
        cvm = result["constant_velocity"]
        result["minADE_vs_cv"] = result["model"]["minADE"] / cvm["minADE"]
        result["minFDE_vs_cv"] = result["model"]["minFDE"] / cvm["minFDE"]
    if occ_ce:
        result["occupancy_ce"] = float(np.mean(occ_ce))
    return result


# ---------------------------------------------------------------------- distributed
def _dist_info() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


# ---------------------------------------------------------------------- training
def fit_dataset_anchors(data: TrainData, cfg: ModelConfig, seed: int) -> torch.Tensor:
    """k-means anchors [K, T, 2] over the training futures of agents in an occupancy class."""
    types = set(cfg.data.occupancy_class_of())
    futures = agent_frame_futures(data.train, types)
    if futures.shape[0] < cfg.num_anchors:
        raise ConfigError(f"only {futures.shape[0]} training futures, fewer than num_anchors={cfg.num_anchors}")
    return torch.from_numpy(fit_anchors(futures, cfg.num_anchors, seed=seed))


def selection_score(metrics: dict) -> tuple[str, float] | None:
    """(name, value) of what ``--eval-every`` minimises: held-out minADE, or occupancy CE for
    occupancy-only models; None when the metrics have neither."""
    if "model" in metrics:
        return "minADE", float(metrics["model"]["minADE"])
    if "occupancy_ce" in metrics:
        return "occupancy_ce", float(metrics["occupancy_ce"])
    return None


def _best_score(path: Path) -> float:
    """The selection score recorded in an existing ``best.safetensors`` (inf if there is none)."""
    if not path.exists():
        return math.inf
    return float(read_header(path)["meta"]["selection"]["score"])


def _load_for_run(path: Path, cfg: ModelConfig, model_type: str, resume: bool) -> Checkpoint:
    """The checkpoint a run continues (``resume``: with its training state) or starts from
    (``--init-from``: its weights and anchors; its optimizer is not used)."""
    where = str(path) if resume else f"--init-from {path}"
    if not path.is_file():
        raise ConfigError(f"{where}: no such checkpoint file")
    ckpt = load_checkpoint(path)
    if ckpt.config != cfg and (resume or model_type != "stopnet" or not grows_into(ckpt.config, cfg)):
        load_checkpoint(path, expected_config=cfg)  # raises the error that names the differences
    if ckpt.model_type != model_type:
        raise ConfigError(f"{where}: a {ckpt.model_type!r} run, --model-type asks for {model_type!r}")
    if resume and (ckpt.train_state is None or ckpt.optimizer_state is None):
        raise ConfigError(f"{path}: has no training state to resume from")
    return ckpt


RUN_FILES = ("last", "best", "model")  # the checkpoint pairs a run writes into RUN_DIR


def _load_config(args: argparse.Namespace) -> ModelConfig:
    if not args.config:
        return model_preset(args.preset)
    path = Path(args.config)
    try:
        return ModelConfig.from_dict(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"--config {path}: cannot read a ModelConfig JSON ({e})") from None
    except (KeyError, TypeError, AttributeError) as e:
        raise ConfigError(f"--config {path}: not a ModelConfig.to_dict() JSON ({e!r})") from None


def _check_out_dir(out_dir: Path, resuming: bool, args: argparse.Namespace, rank: int) -> None:
    """Refuse to replace a run in ``out_dir`` unless ``--overwrite`` (then its checkpoints are removed first)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out {out_dir} is a file, not a run directory")
    if resuming:
        return
    existing = [p for n in RUN_FILES for p in (out_dir / f"{n}.safetensors", out_dir / f"{n}.json") if p.exists()]
    if not existing:
        return
    names = ", ".join(p.name for p in existing)
    if not args.overwrite:
        why = "but no last.safetensors to resume from" if args.resume else "(use --resume to continue it)"
        raise ConfigError(
            f"--out {out_dir} already holds a training run ({names}) {why}; pass --overwrite to replace it, "
            "or choose another --out"
        )
    if rank == 0:
        log.warning("--overwrite: removing the run in %s (%s)", out_dir, names)
        for p in existing:
            p.unlink()


def export_target(name: str, models_dir: Path | None = None, overwrite: bool = False) -> Path:
    """``models_dir/NAME.safetensors`` for a plain model ``name``; ConfigError for a path-like name, or
    when that model exists and ``overwrite`` is False."""
    try:
        plain_name(name)
    except argparse.ArgumentTypeError as e:
        raise ConfigError(f"--export: the model name {e}") from None
    dst = Path(MODELS_DIR if models_dir is None else models_dir) / f"{name}.safetensors"
    if not overwrite and (dst.exists() or dst.with_suffix(".json").exists()):
        raise ConfigError(f"--export {name}: the model {dst} already exists; pass --overwrite to replace it")
    return dst


def _defining_options(meta: dict) -> dict[str, object]:
    """The options that define a run, by flag, as a run's ``meta`` records them (only those it records).

    A resume must repeat them; the others (--steps, --ckpt-every, --eval-every, --threads, --export,
    --no-eval, --quiet) may change. The model config (--preset/--config, --variant, --regression-loss)
    and --model-type are checked against the checkpoint's own config.
    """
    flags = {
        "seed": "--seed",
        "lr": "--lr",
        "batch_size": "--batch-size",
        "clip": "--clip",
        "eval_fraction": "--eval-fraction",
        "eval_k": "--eval-k",
        "lr_schedule": "--lr-schedule / --warmup-steps / --schedule-steps",
    }
    out: dict[str, object] = {flag: meta[key] for key, flag in flags.items() if key in meta}
    if "world_size" in meta and "grad_accum" in meta:  # BatchNorm pieces per step: P processes x G
        out["processes x --grad-accum"] = int(meta["world_size"]) * int(meta["grad_accum"])
    if isinstance(meta.get("augment"), dict):
        out["--augment-rotation"] = meta["augment"].get("rotate")
        out["--augment-scale"] = meta["augment"].get("max_scale")
        out["--augment-ego-shift"] = meta["augment"].get("ego_shift_m", 0.0)  # runs from before: 0 (off)
        out["--augment-ego-turn"] = meta["augment"].get("ego_turn_deg", 0.0)
    if isinstance(meta.get("data"), dict):  # the dataset's identity; the spec's path may move
        out["--data (its scenes)"] = {k: v for k, v in meta["data"].items() if k != "spec"}
    return out


def _check_resume_options(path: Path, stored: dict, given: dict) -> None:
    """ConfigError listing every run-defining option whose value differs from the checkpoint's."""
    recorded = _defining_options(stored)
    now = _defining_options(json.loads(json.dumps(given)))
    key = "--data (its scenes)"
    if isinstance(recorded.get(key), dict) and isinstance(now.get(key), dict):
        # Only what both versions record: a run from before a new identity field (e.g. the sim
        # generator digest, which replaced the manifest's byte digest) still resumes.
        shared = recorded[key].keys() & now[key].keys()
        recorded[key] = {k: recorded[key][k] for k in shared}
        now[key] = {k: now[key][k] for k in shared}
    diffs = [
        f"{flag} {recorded[flag]!r} (checkpoint) vs {now[flag]!r} (given)"
        for flag in recorded
        if flag in now and now[flag] != recorded[flag]
    ]
    if diffs:
        raise ConfigError(
            f"--resume {path}: the run was trained with other options: {'; '.join(diffs)}. Repeat the "
            "checkpoint's values to continue it, or start a new run in another --out"
        )


def train(args: argparse.Namespace) -> dict:
    """Run training as configured by the CLI arguments; returns the final metrics (rank 0)."""
    rank, world = _dist_info()
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = _load_config(args).replace(variant=args.variant, regression_loss=args.regression_loss)
    out_dir = Path(args.out)
    last = out_dir / "last.safetensors"
    if args.export:
        export_target(args.export, overwrite=args.overwrite)  # refuse before training, not after
    resuming = bool(args.resume) and last.exists()
    _check_out_dir(out_dir, resuming, args, rank)
    pieces = world * args.grad_accum
    if args.batch_size % pieces:
        raise ConfigError(f"--batch-size {args.batch_size} must be divisible by processes x --grad-accum = {pieces}")
    meta = {
        "command": args.command,
        "preset": args.config or args.preset,
        "variant": args.variant,
        "seed": args.seed,
        "lr": args.lr,
        "batch_size": args.batch_size,
        "clip": args.clip,
        "world_size": world,
        "grad_accum": args.grad_accum,
        "eval_fraction": args.eval_fraction,
        "eval_k": args.eval_k,
        "augment": {
            "rotate": args.augment_rotation,
            "max_scale": args.augment_scale,
            "ego_shift_m": args.augment_ego_shift,
            "ego_turn_deg": args.augment_ego_turn,
        },
        "lr_schedule": {"name": args.lr_schedule, "warmup_steps": args.warmup_steps},
    }
    if args.lr_schedule == "cosine":  # the cosine's length is part of the run
        meta["lr_schedule"]["total_steps"] = args.schedule_steps or args.steps
    dtype = training_dtype(args.precision)
    meta["precision"] = "bf16" if dtype is not None else "fp32"
    stored = (read_header(last).get("meta") or {}) if resuming else None
    if stored is not None:
        _check_resume_options(last, stored, meta)  # before the data loads: a typo fails fast
    data = load_dataset(args.data, cfg.data, eval_fraction=args.eval_fraction)
    meta["data"] = data.identity
    if stored is not None:
        _check_resume_options(last, stored, meta)
        # The run keeps its first command line; each resume is recorded after it.
        meta["command"] = stored.get("command", meta["command"])
        meta["resumes"] = [*stored.get("resumes", []), {"command": args.command}]

    step, ckpt = 0, None
    # Training-loop seconds of the run so far (earlier commands' from the checkpoint), for --time-budget.
    trained_s = float(stored.get("train_seconds_total", 0.0)) if stored is not None else 0.0
    if resuming:
        ckpt = _load_for_run(last, cfg, args.model_type, resume=True)
        anchors, step = ckpt.anchors, int(ckpt.train_state["step"])
        meta["resumes"][-1]["step"] = step
    elif args.init_from:
        init = _load_for_run(Path(args.init_from), cfg, args.model_type, resume=False)
        anchors = init.anchors
        meta["init_from"] = {
            "path": str(args.init_from),
            "steps": init.meta.get("steps"),
            "sha256": hashlib.sha256(Path(args.init_from).read_bytes()).hexdigest(),
        }
    else:
        anchors = fit_dataset_anchors(data, cfg, args.seed)
    if resuming and "init_from" in stored:
        meta["init_from"] = stored["init_from"]
    torch.manual_seed(args.seed)
    model = build_model(args.model_type, cfg, anchors)
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    if ckpt is None and args.init_from:
        if init.config != cfg:  # a growth (checked in _load_for_run)
            model.load_state_dict(grow_state(init.state_dict, init.config, model))
            log.info("grew %s into this run's config as the same function (stopnet.model.growth)", args.init_from)
        else:
            model.load_state_dict(init.state_dict)
        log.info("started from the weights of %s (step %s)", args.init_from, init.meta.get("steps"))
    if ckpt is not None:
        model.load_state_dict(ckpt.state_dict)
        optimizer.load_state_dict(ckpt.optimizer_state)
        if ckpt.rng_state is not None:
            torch.set_rng_state(ckpt.rng_state)
        log.info("resumed %s at step %d", last, step)
    net: nn.Module = nn.parallel.DistributedDataParallel(model) if world > 1 else model
    anchors = model.anchors

    writer = None
    if rank == 0:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out_dir / "tb"))

    def checkpoint(path: Path, with_optimizer: bool, extra: dict | None = None) -> None:
        state = {"step": step, "seed": args.seed} if with_optimizer else None
        save_checkpoint(
            path,
            model,
            cfg,
            anchors,
            {**meta, "steps": step, "train_seconds_total": round(trained_s, 3), **(extra or {})},
            model_type=args.model_type,
            optimizer=optimizer if with_optimizer else None,
            train_state=state,
        )

    best_path = out_dir / "best.safetensors"
    select = bool(args.eval_every) and rank == 0 and bool(data.eval)
    if args.eval_every and not data.eval:
        raise ConfigError(f"--eval-every needs a held-out split; dataset {args.data!r} has none")
    best = _best_score(best_path) if (select and ckpt is not None) else math.inf

    def heldout_selection() -> None:
        nonlocal best
        metrics = evaluate(model, data.eval, cfg, k=args.eval_k)
        for key, v in metrics.get("model", {}).items():
            writer.add_scalar(f"heldout/{key}", v, step)
        if "occupancy_ce" in metrics:
            writer.add_scalar("heldout/occupancy_ce", metrics["occupancy_ce"], step)
        scored = selection_score(metrics)
        if scored is not None and scored[1] < best:
            by, best = scored
            selection = {"step": step, "score": best, "by": by}
            checkpoint(best_path, with_optimizer=False, extra={"metrics": metrics, "selection": selection})
            log.info("step %d: new best held-out %s %.4f -> %s", step, by, best, best_path)

    augment = Augmentation(
        rotate=args.augment_rotation,
        max_scale=args.augment_scale,
        ego_shift_m=args.augment_ego_shift,
        ego_turn_deg=args.augment_ego_turn,
    )
    n = len(data.train)
    bar = tqdm(total=args.steps, initial=step, disable=rank != 0 or args.quiet, desc="train", dynamic_ncols=True)
    t0 = time.time()
    while step < args.steps and not _budget_spent(trained_s, args.time_budget, world):
        t_step = time.perf_counter()
        net.train()
        lr = learning_rate(step, args.lr, args.lr_schedule, args.schedule_steps or args.steps, args.warmup_steps)
        for group in optimizer.param_groups:
            group["lr"] = lr
        optimizer.zero_grad(set_to_none=True)
        totals: dict[str, float] = {}
        for m in range(args.grad_accum):
            piece = rank * args.grad_accum + m
            idx = sample_indices(n, args.batch_size, step, args.seed, piece, pieces)
            scenes = [data.train[i] for i in idx]
            batch, target = make_batch(scenes, cfg.data, cfg.predicts_occupancy, augment, (args.seed, step, piece))
            sync = contextlib.nullcontext() if (world == 1 or m == args.grad_accum - 1) else net.no_sync()
            with sync, torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype is not None):
                losses = compute_losses(net(batch), batch, cfg, anchors, target)
                (losses["total"] / args.grad_accum).backward()
            for key, v in losses.items():
                totals[key] = totals.get(key, 0.0) + float(v.detach()) / args.grad_accum
        grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip))
        if not math.isfinite(totals["total"]):
            raise FloatingPointError(f"loss became {totals['total']} at step {step}")
        optimizer.step()
        step += 1
        trained_s += time.perf_counter() - t_step  # the optimizer steps only: held-out scoring is not training
        if rank == 0:
            for key, v in totals.items():
                writer.add_scalar(f"loss/{key}", v, step)
            writer.add_scalar("train/grad_norm", grad_norm, step)
            writer.add_scalar("train/lr", lr, step)
            bar.set_postfix(loss=f"{totals['total']:.3g}", ade=f"{totals.get('ade', float('nan')):.2f}")
            bar.update(1)
            if select and step % args.eval_every == 0:
                heldout_selection()
            if step % args.ckpt_every == 0 or step == args.steps or _budget_spent(trained_s, args.time_budget, 1):
                checkpoint(last, with_optimizer=True)
        if args.stop_after is not None and step >= args.stop_after:
            bar.close()
            return {"stopped_at": step}
    bar.close()
    result: dict = {
        "steps": step,
        "train_seconds": round(time.time() - t0, 1),
        "train_seconds_total": round(trained_s, 1),
    }
    if rank == 0:
        if data.eval and not args.no_eval:
            result["eval"] = evaluate(model, data.eval, cfg, k=args.eval_k)
            for key, v in result["eval"].get("model", {}).items():
                writer.add_scalar(f"eval/{key}", v, step)
            log.info("held-out metrics: %s", result["eval"])
        checkpoint(out_dir / "model.safetensors", with_optimizer=False, extra={"metrics": result.get("eval")})
        writer.close()
        if args.export:
            export(out_dir / "model.safetensors", args.export, overwrite=args.overwrite)
    if world > 1:
        dist.barrier()
    return result


def _budget_spent(trained_s: float, budget_s: float | None, world: int) -> bool:
    """Whether the run's training seconds reached ``--time-budget`` (rank 0's clock decides for every process)."""
    if budget_s is None:
        return False
    spent = trained_s >= budget_s
    if world > 1:
        flag = torch.tensor([float(spent)])
        dist.broadcast(flag, src=0)
        spent = bool(flag.item())
    return spent


def export(checkpoint_path: str | Path, name: str, models_dir: Path | None = None, overwrite: bool = False) -> Path:
    """Copy a run's checkpoint, weights only, to ``models_dir/NAME.safetensors`` + ``NAME.json``; returns the path.

    ``name`` must be a plain name (letters, digits, ``_``, ``-``); an existing model of that name is
    replaced only with ``overwrite`` (ConfigError otherwise).
    """
    src = Path(checkpoint_path)
    dst = export_target(name, models_dir, overwrite)
    copy_checkpoint(src, dst, weights_only=True)
    log.info("exported %s -> %s", src, dst)
    return dst


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m stopnet.train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--preset", default="small", choices=sorted(MODEL_PRESETS), help="model/data preset (default: small)"
    )
    p.add_argument(
        "--config", metavar="JSON", help="a ModelConfig JSON file (ModelConfig.to_dict()) instead of --preset"
    )
    p.add_argument("--variant", default="TO", choices=VARIANTS, help="M_T, M_O or M_TO losses (default: TO)")
    p.add_argument("--data", required=True, help="dataset: sim:DIR, eth_ucy:DATA_DIR:FOLD, womd:PATH or av2:PATH")
    p.add_argument("--out", required=True, help="run directory (checkpoints, TensorBoard logs)")
    p.add_argument(
        "--model-type",
        default="stopnet",
        help="registered model: stopnet, raster, pointnet, vectornet (default: stopnet)",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=2000,
        help="optimizer steps in all; on --resume, a larger value continues the run (default: 2000)",
    )
    p.add_argument("--batch-size", type=positive_int, default=8, help="global batch size (default: 8, the paper's)")
    p.add_argument("--lr", type=positive_float, default=4e-4, help="Adam learning rate, > 0 (default: 4e-4)")
    p.add_argument(
        "--lr-schedule",
        default="constant",
        choices=LR_SCHEDULES,
        help=f"constant, or cosine from --lr to {COSINE_FLOOR} x --lr over --steps (default: constant)",
    )
    p.add_argument(
        "--schedule-steps",
        type=non_negative_int,
        default=0,
        metavar="N",
        help="length of the cosine schedule in steps (default 0: --steps); a run may stop before it and resume",
    )
    p.add_argument(
        "--warmup-steps", type=non_negative_int, default=0, help="linear learning-rate warm-up steps (default: 0)"
    )
    p.add_argument(
        "--precision",
        default="auto",
        choices=PRECISIONS,
        help="auto: bf16 autocast where this CPU's bf16 is native and fast (AMX, AVX512-BF16), float32 elsewhere; "
        "bf16 is refused where it would be emulated (default: auto)",
    )
    p.add_argument("--clip", type=positive_float, default=0.1, help="gradient-norm clip, > 0 (default: 0.1)")
    p.add_argument(
        "--regression-loss", default="l2", choices=["l2", "nll"], help="in-anchor regression loss (default: l2)"
    )
    p.add_argument("--grad-accum", type=positive_int, default=1, help="micro-batches per step and process (default: 1)")
    p.add_argument(
        "--seed", type=seed_int, default=0, help="seed of init, anchors, batch order and augmentation (default: 0)"
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from RUN_DIR/last.safetensors if it exists; the options that define the run (--seed, --lr, "
        "--batch-size, --clip, processes x --grad-accum, --augment-*, --eval-fraction, --eval-k, --data and the "
        "model config) must be the checkpoint's, the others (e.g. a larger --steps) may change",
    )
    p.add_argument(
        "--init-from",
        metavar="CKPT",
        help="start a new run from the weights and anchors of this checkpoint (fine-tuning: the optimizer, step "
        "and schedule start afresh; the model config must be the checkpoint's, or it with the history embedding "
        "added to a patch-only decoder, which starts as zero FC columns); recorded in the run's meta",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace what exists: a run in --out (its checkpoints are removed first, unless --resume continues "
        "it) and the --export model; without it both are refused",
    )
    p.add_argument(
        "--ckpt-every", type=positive_int, default=100, help="steps between training checkpoints (default: 100)"
    )
    p.add_argument(
        "--eval-fraction",
        type=float_in(0.0, 1.0, hi_open=True),
        default=0.1,
        help="held-out share of sim/womd/av2 scenes (default: 0.1)",
    )
    p.add_argument(
        "--eval-k", type=positive_int, default=6, help="modes scored by the held-out minADE/minFDE (default: 6)"
    )
    p.add_argument(
        "--eval-every",
        type=non_negative_int,
        default=0,
        metavar="N",
        help="score the held-out split every N steps and keep the best model in RUN_DIR/best.safetensors",
    )
    p.add_argument("--augment-rotation", action="store_true", help="rotate each scene randomly about its origin")
    p.add_argument(
        "--augment-scale",
        type=float_in(1.0),
        default=1.0,
        metavar="S",
        help="scale each scene about its origin by a factor log-uniform in [1/S, S] (default: 1, off)",
    )
    p.add_argument(
        "--augment-ego-shift",
        type=float_in(0.0, 90.0),
        default=0.0,
        metavar="M",
        help="shift everything but the ego by up to M metres along each axis (default: 0, off; "
        "train_data.Augmentation says why)",
    )
    p.add_argument(
        "--augment-ego-turn",
        type=float_in(0.0, 90.0),
        default=0.0,
        metavar="DEG",
        help="then turn everything but the ego about it by up to DEG degrees (default: 0, off)",
    )
    p.add_argument(
        "--time-budget",
        type=positive_float,
        default=None,
        metavar="SECONDS",
        help="stop at the first step at which the run's training seconds (its optimizer steps, over every "
        "resume; meta train_seconds_total) reach SECONDS, or at --steps if sooner: models trained for the "
        "same wall-clock (default: no budget; a resume may change it)",
    )
    p.add_argument("--no-eval", action="store_true", help="skip the held-out evaluation at the end")
    p.add_argument(
        "--export",
        metavar="NAME",
        type=plain_name,
        help="copy the final checkpoint to stopnet/models/NAME.* (a plain name: letters, digits, _ and -)",
    )
    p.add_argument("--threads", type=non_negative_int, default=0, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--stop-after", type=positive_int, default=None, help=argparse.SUPPRESS)  # tests: stop as if killed
    p.add_argument("--command", default=None, help=argparse.SUPPRESS)  # recorded command line override
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    if args.command is None:
        args.command = "python -m stopnet.train " + shlex.join(argv)
    result = train(args)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(result, indent=1))
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    run_main(main)
