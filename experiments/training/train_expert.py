"""Train one helipad expert on its scale regime.

    python -m experiments.train_expert --expert far|near --data DIR --val DIR --epochs E --out weights/far.pt

As the paper: SGD, batch 16, flips / random crops / rotation / colour jitter;
plus a linear warm-up, a cosine learning-rate schedule, an EMA of the
weights (what is saved and validated), a fixed seed, a checkpoint after every
epoch and every ``--checkpoint-every-s`` inside one (``--resume`` continues
from it as the uninterrupted run would), a tqdm bar with the losses, and
COCO mAP on the validation set after each epoch.

Frames (448x448) are resized to the expert's input (832 far, 512 near) with
the same function the expert uses live; to fit two CPU cores, each step
trains on a random crop of that resized image (``--crop``), centred on the
pad or away from it. The network is fully convolutional, so it still runs on
the whole 832 or 512 image at inference.
"""
from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from detector.expert import EXPERT_INPUT_SIZE, Expert, default_config, save_weights
from detector.loss import DetectionLoss
from detector.model import build_model, count_parameters
from common.argtypes import non_negative, non_negative_int, positive_float, positive_int, unit_interval
from experiments.training.coco import coco_map

log = logging.getLogger("train_expert")

DEFAULT_CROP = {"far": 320, "near": 352}  # training crop side, px of the expert's input


def load_split(root: Path, allow_empty: bool = False) -> tuple[list[np.ndarray], list[list], list[list]]:
    """All frames (RGB uint8), their boxes (u, v, w, h, frame px) and decoy boxes of a YOLO dataset.

    Decoy boxes come from the manifest (``decoy_boxes_px``; none when it has
    no such field): they are no labels, only where to aim crops of pad-free frames.
    ``allow_empty``: a dataset of no frames (a mining round that found none; it has its manifest) is
    no error, logged.
    """
    images, boxes = [], []
    files = sorted((root / "images").glob("*.png"))
    if not files and allow_empty and (root / "manifest.jsonl").is_file():
        log.warning("%s holds no frames (a mining round that kept none?): nothing from it", root)
        return [], [], []
    if not files:
        raise SystemExit(f"--data/--val: no images under {root / 'images'}")
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise SystemExit(f"{f}: not a readable image")
        h, w = img.shape[:2]
        lab = root / "labels" / (f.stem + ".txt")
        rows = [list(map(float, line.split()[1:])) for line in lab.read_text().splitlines() if line.strip()]
        images.append(img[..., ::-1].copy())
        boxes.append([[r[0] * w, r[1] * h, r[2] * w, r[3] * h] for r in rows])
    return images, boxes, _decoy_hints(root, files)


def _decoy_hints(root: Path, files: list[Path]) -> list[list]:
    path = root / "manifest.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    by_image = {Path(r.get("image", "")).stem: r.get("decoy_boxes_px") or [] for r in rows}
    return [by_image.get(f.stem, []) for f in files]


def load_splits(roots: list[Path]) -> tuple[list, list, list]:
    """:func:`load_split` of every directory, concatenated."""
    out = ([], [], [])
    for root in roots:
        for acc, part in zip(out, load_split(root, allow_empty=len(roots) > 1)):
            acc.extend(part)
    if not out[0]:
        raise SystemExit(f"--data: no images under any of {', '.join(str(r) for r in roots)}")
    return out


class Augment:
    """Resize to the expert's input, crop, flip, rotate by quarter turns, jitter colour."""

    def __init__(self, input_size: int, crop: int, rng: np.random.Generator):
        self.s, self.c, self.rng = input_size, crop, rng

    def __call__(self, img: np.ndarray, boxes: list, decoys: list = ()) -> tuple[np.ndarray, np.ndarray]:
        rng, s, c = self.rng, self.s, self.c
        scale = s / img.shape[1]
        big = cv2.resize(img, (s, s), interpolation=cv2.INTER_LINEAR)  # == detector.expert.preprocess
        b = np.array(boxes, np.float32).reshape(-1, 4) * scale
        # A pad-free frame's crop is aimed at a decoy as a pad frame's is at the pad.
        aim = b if len(b) else np.array(decoys, np.float32).reshape(-1, 4) * scale
        if len(aim) > 1:  # several decoys in view: aim at one of them
            aim = aim[int(rng.integers(len(aim))):]
        x0, y0 = self._crop_origin(aim)
        out = big[y0:y0 + c, x0:x0 + c]
        b = self._clip(b, x0, y0)
        if rng.random() < 0.5:  # horizontal flip
            out, b[:, 0] = out[:, ::-1], c - b[:, 0]
        k = int(rng.integers(4))  # rotation by k quarter turns (counter-clockwise)
        for _ in range(k):
            out = np.rot90(out)
            b = np.stack([b[:, 1], c - b[:, 0], b[:, 3], b[:, 2]], 1) if len(b) else b
        out = self._jitter(np.ascontiguousarray(out))
        return out, b

    def _crop_origin(self, b):
        rng, s, c = self.rng, self.s, self.c
        if c >= s:
            return 0, 0
        if len(b) and rng.random() < 0.75:
            u, v, w, h = b[0]
            # Keep the whole box in the crop when it fits, else a window inside it.
            lo_x, hi_x = (u + w / 2 - c, u - w / 2) if w < c else (u - w / 2, u + w / 2 - c)
            lo_y, hi_y = (v + h / 2 - c, v - h / 2) if h < c else (v - h / 2, v + h / 2 - c)
            x0 = rng.uniform(min(lo_x, hi_x), max(lo_x, hi_x))
            y0 = rng.uniform(min(lo_y, hi_y), max(lo_y, hi_y))
        else:
            x0, y0 = rng.uniform(0, s - c, 2)
        return int(np.clip(x0, 0, s - c)), int(np.clip(y0, 0, s - c))

    def _clip(self, b, x0, y0):
        c = self.c
        if not len(b):
            return b
        x_lo = np.clip(b[:, 0] - b[:, 2] / 2 - x0, 0, c)
        x_hi = np.clip(b[:, 0] + b[:, 2] / 2 - x0, 0, c)
        y_lo = np.clip(b[:, 1] - b[:, 3] / 2 - y0, 0, c)
        y_hi = np.clip(b[:, 1] + b[:, 3] / 2 - y0, 0, c)
        area = (x_hi - x_lo) * (y_hi - y_lo)
        # A box cut to a sliver is dropped: too little of the pad is left to learn from.
        keep = (area >= 0.3 * b[:, 2] * b[:, 3]) | ((x_hi - x_lo) >= 0.5 * c) | ((y_hi - y_lo) >= 0.5 * c)
        keep &= (x_hi - x_lo >= 2) & (y_hi - y_lo >= 2)
        out = np.stack([(x_lo + x_hi) / 2, (y_lo + y_hi) / 2, x_hi - x_lo, y_hi - y_lo], 1)
        return out[keep]

    def _jitter(self, img):
        rng = self.rng
        gain = rng.uniform(0.7, 1.3) * rng.uniform(0.92, 1.08, 3)
        contrast = rng.uniform(0.75, 1.25)
        f = img.astype(np.float32)
        mean = f.mean()
        f = (f - mean) * contrast + mean
        return np.clip(f * gain, 0, 255).astype(np.uint8)


def make_batch(aug: Augment, images, boxes, idx, decoys=None) -> tuple[torch.Tensor, torch.Tensor]:
    ims, targets = [], []
    for j, i in enumerate(idx):
        im, b = aug(images[i], boxes[i], decoys[i] if decoys else ())
        ims.append(im)
        c = aug.c
        for u, v, w, h in b:
            targets.append([j, 0, u / c, v / c, w / c, h / c])
    x = torch.from_numpy(np.stack(ims)).permute(0, 3, 1, 2).float().div_(255.0)
    t = torch.tensor(targets, dtype=torch.float32).reshape(-1, 6)
    return x.contiguous(memory_format=torch.channels_last), t


class ModelEMA:
    """Exponential moving average of the weights; ramps up so early updates count."""

    def __init__(self, model, decay: float = 0.999, tau: float = 300.0):
        self.ema = copy.deepcopy(model).eval()
        self.decay, self.tau, self.updates = decay, tau, 0
        for p in self.ema.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.tau))
        msd = model.state_dict()
        for k, v in self.ema.state_dict().items():
            if v.dtype.is_floating_point:
                v.mul_(d).add_(msd[k].detach(), alpha=1 - d)
            else:
                v.copy_(msd[k])


def validate(model, input_size: int, images, boxes, conf: float = 0.001) -> dict:
    """COCO mAP of a model (full-size inference, as live) on frames with boxes."""
    expert = Expert(model=model, cfg=model.cfg, input_size=input_size, conf_threshold=conf,
                    threads=torch.get_num_threads(), trace=len(images) > 20)  # tracing pays off only over many
    dets = [expert.detect(im) for im in images]
    m = coco_map(boxes, dets)
    m.pop("precision_curve", None)
    return m


def lr_at(it: int, total: int, warmup: int, lr0: float, lrf: float) -> float:
    if it < warmup:
        return lr0 * (it + 1) / warmup
    p = (it - warmup) / max(1, total - warmup)
    return lr0 * (lrf + (1 - lrf) * 0.5 * (1 + math.cos(math.pi * p)))


def make_optimizer(model, lr: float, momentum: float, weight_decay: float):
    decay, no_decay = [], []
    for n, p in model.named_parameters():
        (no_decay if p.ndim <= 1 else decay).append(p)  # no decay on biases and BN
    return torch.optim.SGD([{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
                           lr=lr, momentum=momentum, nesterov=True)


def train(args) -> dict:
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    size = EXPERT_INPUT_SIZE[args.expert]
    crop = args.crop or DEFAULT_CROP[args.expert]
    images, boxes, decoys = load_splits(args.data)
    val = load_split(args.val)[:2] if args.val else None
    if args.val_n and val:
        val = (val[0][: args.val_n], val[1][: args.val_n])
    cfg = default_config(args.expert)
    model = build_model(cfg).train()
    if args.init:
        from detector.expert import init_from

        args.init_meta = lineage(args.init, init_from(args.init, model))
        log.info("starting from %s (fine-tuning)", args.init)
    log.info("%s expert: %d parameters, input %d, crop %d, %d train images%s", args.expert, count_parameters(model),
             size, crop, len(images), f", {len(val[0])} val" if val else "")
    loss_fn = DetectionLoss(model)
    opt = make_optimizer(model, args.lr, args.momentum, args.weight_decay)
    ema = ModelEMA(model)
    per_epoch = max(1, len(images) // args.batch)
    total = per_epoch * args.epochs
    warmup = min(args.warmup_iters, total // 3)
    ckpt_path = Path(str(args.out) + ".ckpt")
    start_epoch, history, t_spent, within = 0, [], 0.0, None
    if args.resume and ckpt_path.exists():
        ck = torch.load(ckpt_path, weights_only=False)
        model.load_state_dict(ck["model"])
        ema.ema.load_state_dict(ck["ema"])
        ema.updates = ck["ema_updates"]
        opt.load_state_dict(ck["opt"])
        start_epoch, history, t_spent = ck["epoch"], ck["history"], ck.get("time_s", 0.0)
        within = ck.get("within")  # saved inside an epoch: its order, position and random state
        random_state = within if within is not None else ck.get("random")  # "random": saved at an epoch's end
        if random_state is not None:  # the draws go on as the uninterrupted run's would
            rng.bit_generator.state = random_state["rng"]
            torch.set_rng_state(random_state["torch_rng"])
        else:  # a checkpoint from before the random state was kept: re-seeded, a valid but different run
            rng = np.random.default_rng([args.seed, start_epoch])
            torch.manual_seed(args.seed + start_epoch)
        log.info("resumed from %s at epoch %d%s", ckpt_path, start_epoch + (within is not None),
                 f", step {within['iter']} of {per_epoch}" if within else "")
    aug = Augment(size, crop, rng)
    for epoch in range(start_epoch, args.epochs):
        t0, saved = time.time(), time.monotonic()
        model.train()
        order, first = (within["order"], within["iter"]) if within else (rng.permutation(len(images)), 0)
        within = None
        bar = tqdm(range(first, per_epoch), initial=first, total=per_epoch,
                   desc=f"{args.expert} epoch {epoch + 1}/{args.epochs}", unit="it")
        for k in bar:
            it = epoch * per_epoch + k
            for g in opt.param_groups:
                g["lr"] = lr_at(it, total, warmup, args.lr, args.lrf)
            x, t = make_batch(aug, images, boxes, order[k * args.batch:(k + 1) * args.batch], decoys)
            loss, parts = loss_fn(model(x), t, crop)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            ema.update(model)
            bar.set_postfix(box=f"{parts['box']:.3f}", cls=f"{parts['cls']:.3f}", dfl=f"{parts['dfl']:.3f}",
                            lr=f"{opt.param_groups[0]['lr']:.4f}")
            if 0 < args.checkpoint_every_s <= time.monotonic() - saved and k + 1 < per_epoch:
                t_spent, t0, saved = t_spent + time.time() - t0, time.time(), time.monotonic()
                _checkpoint(ckpt_path, model, ema, opt, epoch, history, t_spent,
                            within={"iter": k + 1, "order": order, **_random_state(rng)})
        # parts is the epoch's last step: a mid-epoch checkpoint is only taken before that step, so it always runs
        entry = {"epoch": epoch + 1, "loss": {k: float(v) for k, v in parts.items()}}
        if val and ((epoch + 1) % args.val_every == 0 or epoch + 1 == args.epochs):
            entry["val"] = validate(ema.ema, size, *val)
            log.info("epoch %d: val mAP50 %.3f mAP50-95 %.3f", epoch + 1, entry["val"]["map50"],
                     entry["val"]["map50_95"])
        t_spent += time.time() - t0
        history.append(entry)
        _checkpoint(ckpt_path, model, ema, opt, epoch + 1, history, t_spent, random=_random_state(rng))
        _save(args, ema.ema, cfg, size, crop, history, t_spent, len(images))
    return {"history": history, "time_s": t_spent}


def _random_state(rng: np.random.Generator) -> dict:
    """Both random streams a training draws from (augmentation and sample order; torch's)."""
    return {"rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state()}


def _checkpoint(path: Path, model, ema, opt, epoch: int, history: list, t_spent: float, within=None,
                random=None) -> None:
    """Everything ``--resume`` needs, written whole or not at all (a kill mid-write keeps the last one).
    ``within``: saved inside epoch ``epoch + 1`` (its next step, sample order and random state); ``random``:
    saved at the end of epoch ``epoch`` (the random state the next epoch starts from)."""
    state = {"model": model.state_dict(), "ema": ema.ema.state_dict(), "ema_updates": ema.updates,
             "opt": opt.state_dict(), "epoch": epoch, "history": history, "time_s": t_spent}
    if within is not None:
        state["within"] = within
    if random is not None:
        state["random"] = random
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def lineage(path: Path, meta: dict) -> dict:
    """What a fine-tuned file started from: the parent file's training, and its own parents."""
    keep = ("epochs", "batch", "crop", "lr", "seed", "train_images", "data", "train_time_s", "command", "init")
    return {"weights": str(path), **{k: meta[k] for k in keep if k in meta}}


def _save(args, model, cfg, size, crop, history, t_spent, n_train):
    meta = {"expert": args.expert, "epochs": len(history), "batch": args.batch, "crop": crop, "lr": args.lr,
            "optimizer": "SGD nesterov", "seed": args.seed, "train_images": n_train,
            "data": " ".join(map(str, args.data)),
            "val": str(args.val), "train_time_s": round(t_spent, 1), "history": history,
            "command": "python -m experiments.train_expert " + " ".join(sys.argv[1:])}
    if getattr(args, "init_meta", None):
        meta["init"] = args.init_meta
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_weights(args.out, model, cfg, size, meta)


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.train_expert", description=__doc__.splitlines()[0])
    p.add_argument("--expert", required=True, choices=tuple(EXPERT_INPUT_SIZE))
    p.add_argument("--data", required=True, type=Path, nargs="+", metavar="DIR",
                   help="training dataset directories (make_dataset output), used together")
    p.add_argument("--val", type=Path, default=None, help="validation dataset directory")
    p.add_argument("--val-n", type=non_negative_int("--val-n"), default=0,
                   help="use only the first N validation images (0 = all)")
    p.add_argument("--val-every", type=positive_int("--val-every"), default=1, help="validate every N epochs")
    p.add_argument("--epochs", type=positive_int("--epochs"), default=10)
    p.add_argument("--out", type=Path, required=True, help="weights file to write (EMA weights, after every epoch)")
    p.add_argument("--batch", type=positive_int("--batch"), default=16, help="images per step (paper: 16)")
    p.add_argument("--crop", type=non_negative_int("--crop"), default=0,
                   help="training crop side in input px (0 = expert default)")
    p.add_argument("--lr", type=positive_float("--lr"), default=0.01, help="peak SGD learning rate")
    p.add_argument("--lrf", type=unit_interval("--lrf"), default=0.02,
                   help="final learning rate as a fraction of --lr, 0..1")
    p.add_argument("--momentum", type=unit_interval("--momentum", closed_high=False), default=0.937,
                   help="0..1 (not 1)")
    p.add_argument("--weight-decay", type=non_negative("--weight-decay"), default=5e-4)
    p.add_argument("--warmup-iters", type=non_negative_int("--warmup-iters"), default=200)
    p.add_argument("--threads", type=positive_int("--threads"), default=2, help="torch threads")
    p.add_argument("--seed", type=non_negative_int("--seed"), default=0)
    p.add_argument("--resume", action="store_true", help="continue from OUT.ckpt")
    p.add_argument("--checkpoint-every-s", type=non_negative("--checkpoint-every-s"), default=300.0,
                   help="also write OUT.ckpt inside an epoch this often, s of wall time (0: at epoch ends only); "
                        "a killed run resumed from it trains on as the uninterrupted one would")
    p.add_argument("--init", type=Path, default=None, metavar="WEIGHTS",
                   help="start from these weights instead of random ones (fine-tuning; same architecture)")
    a = p.parse_args(argv)
    if a.crop and (a.crop % 32 or a.crop < 64):
        p.error(f"--crop must be a multiple of 32 and >= 64, got {a.crop}")
    return a


def main(argv=None) -> dict:
    return train(parse_args(argv))


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    main()
