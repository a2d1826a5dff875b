"""The LiteDet training loop: seeded, on a wall-time budget (warm-up, then cosine decay
over the budget) or, with ``--steps N``, over N steps (the same schedule on any machine,
however loaded), a checkpoint every ``--ckpt-every`` steps so a run can be stopped early
and exported from its last checkpoint.

The backbone's stem and first three blocks (strides 2 and 4: edges and colour blobs) stay
frozen at their ImageNet weights, BatchNorm statistics included; that halves a step's time
on a CPU.  The rest of the backbone learns at ``--backbone-lr-mult`` times the neck's and
heads' rate.  Losses and targets are ContainerNet's (focal loss on the Gaussian centre heat
map, GIoU on the box distances)."""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from . import td
from .data import Mixer, training_photos
from .net import build_net, widen_to_stride_4

FROZEN_BLOCKS = 3


def freeze_early(net, n_blocks: int = FROZEN_BLOCKS):
    """No gradient (and eval-mode BatchNorm) for the stem and the first ``n_blocks`` blocks."""
    mods = [net.backbone.stem] + list(net.backbone.blocks[:n_blocks])
    for m in mods:
        for p in m.parameters():
            p.requires_grad_(False)
    return mods


def set_train(net, frozen):
    net.train()
    for m in frozen:
        m.eval()


def init_file_stride(path) -> int:
    """The heat map's stride of a checkpoint (.pt) or export (.onnx, metadata ``vat_stride``)."""
    if str(path).endswith(".onnx"):
        import onnx
        meta = {e.key: e.value for e in onnx.load(str(path)).metadata_props}
        return int(meta.get("vat_stride", 8))
    import torch
    return int(torch.load(path, map_location="cpu").get("stride", 8))


def cmd_train(a):
    import torch
    torch.manual_seed(td.SEED)
    torch.set_num_threads(a.threads)
    photos, held = training_photos(Path(a.photos))
    mix = Mixer(Path(a.cache), photos, a.input, a.undistort_prob, a.tile_share)
    print(f"train: {len(mix.sim.sim)} simulated views, {len(photos)} real photos "
          f"(held out: {len(held)}, every 5th by sorted name), {len(mix.crops.items)} real crops", flush=True)
    rng = np.random.default_rng(td.SEED)
    net = build_net(pretrained=not a.init, stride=a.stride)
    start_step = 0
    if a.init:
        init_stride = init_file_stride(a.init)
        base = net if init_stride == a.stride else build_net(pretrained=False, stride=init_stride)
        if init_stride > a.stride:
            print(f"train: a stride-{a.stride} net from stride-{init_stride} weights (its stride-4 branch "
                  "starts at zero)", flush=True)
        elif init_stride < a.stride:
            raise SystemExit(f"train: {a.init} is a stride-{init_stride} model; it cannot start a stride-{a.stride} one")
    if a.init.endswith(".onnx"):  # the committed model: weights recovered, BatchNorm re-measured
        calib = []
        for _ in range(8):
            imgs = [td.to_input(mix.sample("frame", rng)[0]) for _ in range(8)]
            calib.append(torch.from_numpy(np.stack(imgs)))
        base = td.recover_from_onnx(base, a.init, calib, (mix.frame[1], mix.frame[0]))
        print(f"train: starting from {a.init} (weights recovered from the export, "
              f"BatchNorm statistics measured on {8 * len(calib)} frames)", flush=True)
    elif a.init:
        ck = torch.load(a.init, map_location="cpu")
        base.load_state_dict(ck["model"])
        print(f"train: starting from {a.init}", flush=True)
    if a.init and base is not net:
        net = widen_to_stride_4(base, net)
    frozen = freeze_early(net, a.frozen_blocks)
    bb = [p for n, p in net.named_parameters() if p.requires_grad and n.startswith("backbone.")]
    rest = [p for n, p in net.named_parameters() if p.requires_grad and not n.startswith("backbone.")]
    opt = torch.optim.AdamW([{"params": bb, "mult": a.backbone_lr_mult}, {"params": rest, "mult": 1.0}],
                            lr=a.lr, weight_decay=1e-4)
    n_params = sum(p.numel() for p in net.parameters())
    n_train = sum(p.numel() for p in bb + rest)
    print(f"train: LiteDet (efficientnet-lite0), {n_params / 1e6:.2f} M parameters, {n_train / 1e6:.2f} M trained", flush=True)
    budget = a.minutes * 60
    t0 = time.time()
    step, seen, log_l = start_step, 0, []
    ckpt = Path(a.cache) / f"{a.name}.pt"
    set_train(net, frozen)
    while True:
        if a.steps:  # the schedule by steps: a rerun follows it exactly, however loaded the machine
            frac = step / a.steps
        else:  # by wall time: as far as the budget allows on this machine
            frac = min((time.time() - t0) / budget, 1.0) if budget > 0 else 1.0
        if frac >= 1.0 or (a.max_steps and step >= a.max_steps) or Path(a.cache, f"{a.name}.stop").exists():
            break
        lr = a.lr * min(1.0, (step + 1) / a.warmup) * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac)))
        for g in opt.param_groups:
            g["lr"] = lr * g["mult"]
        shape = "square" if rng.random() < a.square_frac else "frame"
        canvas = mix.square if shape == "square" else mix.frame
        bsz = a.batch if shape == "square" else int(a.batch * mix.square[1] / mix.frame[1])
        imgs, hts, igs, rts, rws = [], [], [], [], []
        for _ in range(bsz):
            img, boxes, ignore, _ = mix.sample(shape, rng)
            ht, ig, rt, rw = td.targets(boxes, ignore, canvas, stride=a.stride)
            imgs.append(td.to_input(img))
            hts.append(ht), igs.append(ig), rts.append(rt), rws.append(rw)
        heat, dist = net(torch.from_numpy(np.stack(imgs)))
        l_heat, l_box = td.losses(heat, dist, *(torch.from_numpy(np.stack(v)) for v in (hts, igs, rts, rws)), torch,
                                  stride=a.stride)
        loss = l_heat + a.box_weight * l_box
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        step += 1
        seen += bsz
        log_l.append((l_heat.item(), l_box.item()))
        if step % 10 == 0:
            lh, lb = np.mean(log_l, axis=0)
            log_l = []
            el = time.time() - t0
            print(f"train: step {step}, {seen} samples, {seen / el:.2f} img/s, lr {lr:.2e}, heat {lh:.3f}, "
                  f"giou {lb:.3f}, {el / 60:.1f} min", flush=True)
        if step % 100 == 0:
            n0 = len(mix.sim.sim)
            mix.sim.sim = sorted((Path(a.cache) / "sim").glob("*.json"))
            if len(mix.sim.sim) != n0:
                print(f"train: {len(mix.sim.sim)} simulated views now", flush=True)
        if step % a.ckpt_every == 0:
            torch.save({"model": net.state_dict(), "step": step, "seen": seen, "stride": a.stride}, ckpt)
            torch.save({"model": net.state_dict(), "step": step, "seen": seen, "stride": a.stride}, ckpt.with_name(f"{a.name}_s{step}.pt"))
    info = {"init": a.init, "input": a.input, "stride": a.stride, "steps": step,
            "schedule": f"{a.steps} steps" if a.steps else f"{a.minutes} min", "samples": seen,
            "minutes": (time.time() - t0) / 60,
            "batch": a.batch, "square_frac": a.square_frac, "sim_views": len(mix.sim.sim), "photos_train": len(photos),
            "photos_held_out": len(held), "params": n_params, "trained_params": n_train, "lr": a.lr,
            "backbone_lr_mult": a.backbone_lr_mult, "frozen_blocks": a.frozen_blocks,
            "undistort_prob": a.undistort_prob, "tile_share": a.tile_share, "kinds": mix.counts, "seed": td.SEED}
    torch.save({"model": net.state_dict(), "step": step, "seen": seen, "stride": a.stride, "info": info}, ckpt)
    Path(a.cache, f"{a.name}_info.json").write_text(json.dumps(info, indent=1))
    print(f"train: done, {step} steps, {seen} samples in {info['minutes']:.1f} min -> {ckpt}; kinds {mix.counts}", flush=True)


def add_args(t):
    t.add_argument("--cache", default="/tmp/vat_det_cache")
    t.add_argument("--photos", default=str(td.PHOTOS))
    t.add_argument("--minutes", type=float, default=90.0, help="wall-time budget (the schedule follows it)")
    t.add_argument("--max-steps", type=int, default=0, help="stop after this many steps (0: the budget only)")
    t.add_argument("--steps", type=int, default=0,
                   help="run this many steps, the learning-rate schedule following them instead of "
                        "--minutes (reproducible on any machine; 0: the wall-time budget)")
    t.add_argument("--batch", type=int, default=8, help="square batch size (frame batches: as many pixels)")
    t.add_argument("--square-frac", type=float, default=0.5, help="share of square (photo) batches")
    t.add_argument("--lr", type=float, default=2e-3)
    t.add_argument("--backbone-lr-mult", type=float, default=0.3)
    t.add_argument("--frozen-blocks", type=int, default=FROZEN_BLOCKS)
    t.add_argument("--warmup", type=int, default=60)
    t.add_argument("--undistort-prob", type=float, default=0.15)
    t.add_argument("--tile-share", type=float, default=0.0,
                   help="share of the square samples that are one tile of a photo, cut as detect.tiles [2, 3] cuts it")
    t.add_argument("--box-weight", type=float, default=5.0)
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--ckpt-every", type=int, default=100)
    t.add_argument("--input", type=int, default=320, help="square input size (multiple of 64)")
    t.add_argument("--name", default="litedet")
    t.add_argument("--stride", type=int, choices=(8, 4), default=8,
                   help="the heat map's stride: 4 adds a stride-4 level (crowded, distant containers); a stride-8 "
                        "--init starts it with the new level adding nothing")
    t.add_argument("--init", default="",
                   help="resume weights from this checkpoint (.pt) or exported model (.onnx, e.g. the committed "
                        "vat/models/container_detector_lite0.onnx: weights recovered, BatchNorm statistics re-measured)")
