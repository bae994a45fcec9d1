#!/usr/bin/env python3
"""Train an SCV-Stereo model on procedural stereo scenes (CPU).

Examples (from the repository root)::

    VENV=$(.ci/venv.sh)
    $VENV/bin/python training/train.py --config fast --minutes 20
    $VENV/bin/python training/train.py --config fast --minutes 600 --resume   # continue

Writes ``training/runs/<name>/ckpt.pt`` (every ``--ckpt-minutes`` and at the end;
includes the best-validation weights), ``training/runs/<name>/log.jsonl`` (one JSON
object per line: ``{"type": "train"|"val"|"start"|"end", ...}``). ``--resume``
continues from ``ckpt.pt`` with the same data stream (sample seeds derive from the
step number), optimiser state and counters; a resumed run appends to the log.

Training recipe (levers from docs/accuracy.md / shared notes):
* loss = eq. (4) sequence loss + ``--cv-weight`` x cross-entropy on the dense
  quarter-resolution cost volume (two-bin target at gt/4, non-occluded pixels);
* crop/batch curriculum: small crops early, larger later (``--schedule``);
* a fraction ``--seq-frac`` of steps are warm-start sequence steps: frame 0 cold
  with ``iters`` iterations, the next frames warm-started from the carried
  (detached) state with ``--warm-iters`` iterations, all frames in one loss;
* held-out validation (seeds >= 10_000_000) every ``--val-minutes``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from scv import data as sdata  # noqa: E402
from scv.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from scv.config import ScvConfig, preset  # noqa: E402
from scv.loss import cost_volume_ce, sequence_loss  # noqa: E402
from scv.metrics import accumulate, disparity_metrics  # noqa: E402
from scv.model import ScvStereo, count_params  # noqa: E402

# Runs live in training/runs/<name>; SCV_RUNS_DIR moves them (tests).
RUNS = Path(os.environ.get("SCV_RUNS_DIR") or Path(__file__).resolve().parent / "runs")

# (first step, batch, height, width): small crops early, larger later.
DEFAULT_SCHEDULE = "0:8x64x128,800:6x96x192,2500:4x128x256,8000:4x160x320"


def parse_schedule(s: str) -> list[tuple[int, int, int, int]]:
    out = []
    for part in s.split(","):
        step, spec = part.split(":")
        b, h, w = (int(v) for v in spec.lower().split("x"))
        if h % 8 or w % 8:
            raise ValueError(f"crop {h}x{w} must be a multiple of 8")
        out.append((int(step), b, h, w))
    out.sort()
    if out[0][0] != 0:
        raise ValueError("schedule must start at step 0")
    return out


def learning_rate(args, step: int) -> float:
    """The lr of ``step``: linear warm-up, a halving every ``--lr-halflife`` steps, then
    from ``--anneal-start`` a cosine decay over ``--anneal-steps`` steps to
    ``--anneal-min-frac`` of that, held there afterwards."""
    lr = args.lr * min(1.0, (step + 1) / args.warmup) * 0.5 ** (step / args.lr_halflife)
    start = getattr(args, "anneal_start", None)
    if start is None or step < start:
        return lr
    frac = min(1.0, (step - start) / max(1, args.anneal_steps))
    lo = args.anneal_min_frac
    return lr * (lo + (1.0 - lo) * 0.5 * (1.0 + math.cos(math.pi * frac)))


def stage(schedule, step):
    cur = schedule[0]
    for st in schedule:
        if step >= st[0]:
            cur = st
    return cur[1:]


class StepData(torch.utils.data.Dataset):
    """Batch for training step ``i`` (deterministic in ``i`` and the arguments)."""

    def __init__(self, args, schedule):
        self.args = args
        self.schedule = schedule

    def __len__(self):
        return 1 << 40

    def is_seq(self, i):
        rng = np.random.default_rng(sdata.train_seed(i) ^ 0x5EED)
        return rng.random() < self.args.seq_frac

    def render_scale(self, index):
        """``--render-scale-frac`` of the stills are rendered at a scale uniform in
        ``[1, --max-render-scale]`` and area-averaged down (finer texture per pixel); 1 otherwise.
        Drawn from its own stream: every other sample keeps its seed's scene."""
        a = self.args
        if a.render_scale_frac <= 0 or a.max_render_scale <= 1:
            return 1.0
        rng = np.random.default_rng(sdata.train_seed(index) ^ 0x5CA1E)
        use, k = rng.random(), rng.uniform(1.0, a.max_render_scale)
        return float(k) if use < a.render_scale_frac else 1.0

    def is_3d(self, index):
        """``--scenes3d-frac`` of the stills are 3D scenes (:mod:`scv.scenes3d`), drawn from
        their own stream so every other sample keeps its seed's scene."""
        if self.args.scenes3d_frac <= 0:
            return False
        rng = np.random.default_rng(sdata.train_seed(index) ^ 0x3D5CE)
        return bool(rng.random() < self.args.scenes3d_frac)

    def camera_rng(self, index):
        """``--camera-frac`` of the layered stills are recorded through the camera model of
        :func:`scv.scenes3d.camera_pipeline` instead of the layered scenes' photometric changes;
        returns that sample's generator (its own stream), or None for the others."""
        if self.args.camera_frac <= 0:
            return None
        rng = np.random.default_rng(sdata.train_seed(index) ^ 0xCA3E7A)
        return rng if rng.random() < self.args.camera_frac else None

    def still(self, index, H, W, difficulty):
        a = self.args
        seed = sdata.train_seed(index)
        if self.is_3d(index):
            from scv import scenes3d
            return scenes3d.make_sample3d(seed, H, W, max_disp=a.max_disp,
                                          max_yjitter_px=a.scenes3d_yjitter_px)
        cam_rng = self.camera_rng(index)
        s = sdata.make_sample(seed, H, W, max_disp=a.max_disp, photometric=cam_rng is None,
                              difficulty=difficulty, large_disp_frac=a.large_disp_frac,
                              max_yjitter_px=a.max_yjitter_px, supersample=a.supersample,
                              render_scale=self.render_scale(index))
        if cam_rng is not None:
            from scv import scenes3d
            # The clean render is display-encoded; the camera model takes linear light.
            lin = [(s[k].astype(np.float32) / 255.0) ** 2.2 for k in ("left", "right")]
            s["left"], s["right"] = scenes3d.camera_pipeline(cam_rng, lin[0], lin[1])
        return s

    def __getitem__(self, i):
        a = self.args
        B, H, W = stage(self.schedule, i)
        difficulty = min(1.0, a.difficulty0 + (1 - a.difficulty0) * i / max(1, a.curriculum_steps))
        if self.is_seq(i):
            T = a.seq_len
            seqs = [sdata.render_sequence(sdata.train_seed(i * 64 + b), T, H, W, max_disp=a.max_disp,
                                          motion=a.motion, cut_prob=0.0, difficulty=difficulty,
                                          large_disp_frac=a.large_disp_frac,
                                          max_yjitter_px=a.max_yjitter_px, supersample=a.supersample)
                    for b in range(max(1, B // 2))]
            frames = [sdata.stack([s[t] for s in seqs]) for t in range(T)]
            return {"kind": "seq", "frames": frames}
        samples = [self.still(i * 64 + b, H, W, difficulty) for b in range(B)]
        return {"kind": "still", "frames": [sdata.stack(samples)]}


def ignore_stop_signals(_worker_id):
    """Data workers leave SIGTERM / SIGINT to the training process (which stops cleanly and
    then ends them), so a signal sent to the whole process group stops the run cleanly too."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def to_t(batch):
    return {k: v if torch.is_tensor(v) else torch.from_numpy(v) for k, v in batch.items()}


def validation_set(n: int, h: int, w: int, max_disp: float):
    return [sdata.make_sample(sdata.val_seed(i), h, w, max_disp=max_disp) for i in range(n)]


def validation_set3d(n: int, h: int, w: int, max_disp: float):
    from scv import scenes3d
    return [scenes3d.make_sample3d(sdata.val_seed(i), h, w, max_disp=max_disp) for i in range(n)]


@torch.no_grad()
def validate(model, val, iters, real=None, val3d=()):
    model.eval()
    res = {}
    for prefix, samples in (("val_", val), ("val3d_", val3d)):
        rows = []
        for s in samples:
            out = model(torch.from_numpy(s["left"][None]), torch.from_numpy(s["right"][None]), iters=iters)
            rows.append(disparity_metrics(out["disp_full"][-1][0].numpy(), s["disp"]))
        if rows:
            res.update({prefix + k: v for k, v in accumulate(rows).items() if k != "n"})
    if real is not None:
        out = model(torch.from_numpy(real["left"][None]), torch.from_numpy(real["right"][None]), iters=iters)
        m = disparity_metrics(out["disp_full"][-1][0].numpy(), real["disp"])
        res.update({"real_" + k: v for k, v in m.items() if k != "n"})
    model.train()
    return res


def trim_log(log_path: Path, step: int) -> int:
    """Drops the records of ``log_path`` past ``step`` (written after the checkpoint a resumed
    run restarts from, so they would be logged twice) and returns how many; atomic."""
    if not log_path.exists():
        return 0
    lines = [line for line in log_path.read_text().splitlines() if line.strip()]
    keep = [line for line in lines if json.loads(line).get("step", 0) <= step]
    if len(keep) == len(lines):
        return 0
    tmp = log_path.with_name(log_path.name + ".tmp")
    tmp.write_text("".join(line + "\n" for line in keep))
    os.replace(tmp, log_path)
    return len(lines) - len(keep)


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``train.py`` (also read by eval.py for the flags' defaults)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="fast", help="preset: fast, accurate, paper")
    ap.add_argument("--name", default=None, help="run name (default: the preset name)")
    ap.add_argument("--minutes", type=float, default=20.0, help="wall-clock budget of this invocation")
    ap.add_argument("--max-steps", type=int, default=None, help="stop at this total step count")
    ap.add_argument("--resume", action="store_true", help="continue from runs/<name>/ckpt.pt")
    ap.add_argument("--seed", type=int, default=0, help="weight initialisation seed")
    ap.add_argument("--lr", type=float, default=4e-4)
    ap.add_argument("--lr-halflife", type=float, default=30000, help="steps per halving of the lr")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--anneal-start", type=int, default=None,
                    help="step where a cosine lr decay begins (kept from the checkpoint on --resume)")
    ap.add_argument("--anneal-steps", type=int, default=4000, help="length of the cosine decay")
    ap.add_argument("--anneal-min-frac", type=float, default=0.03, help="lr fraction at its end")
    ap.add_argument("--wdecay", type=float, default=1e-5)
    ap.add_argument("--clip", type=float, default=1.0)
    ap.add_argument("--cv-weight", type=float, default=1.0, help="cost-volume cross-entropy weight")
    ap.add_argument("--loss-beta", type=float, default=1.0,
                    help="smooth-L1 threshold of the sequence loss in px (eq. 4: 1, quadratic "
                         "below it so sub-pixel errors get a fading gradient; 0: plain L1)")
    ap.add_argument("--schedule", default=DEFAULT_SCHEDULE, help="step:BxHxW,... crop curriculum")
    ap.add_argument("--seq-frac", type=float, default=0.3, help="fraction of warm-start sequence steps")
    ap.add_argument("--seq-len", type=int, default=3)
    ap.add_argument("--warm-iters", type=int, default=2)
    ap.add_argument("--motion", type=float, default=1.5, help="sequence motion, px/frame")
    ap.add_argument("--difficulty0", type=float, default=0.5, help="initial scene difficulty (0..1]")
    ap.add_argument("--curriculum-steps", type=int, default=3000)
    ap.add_argument("--large-disp-frac", type=float, default=0.0,
                    help="fraction of scenes whose largest disparity is drawn from the upper half "
                         "of the range instead of log-uniformly (more near objects)")
    ap.add_argument("--max-yjitter-px", type=float, default=0.0,
                    help="half of the scenes get a vertical misalignment of the right view uniform "
                         "in +-this many px (residual rectification error); 0 keeps every seed's scene")
    ap.add_argument("--supersample", type=int, default=1,
                    help="render each pixel as the mean of s x s samples over its area (camera-like "
                         "anti-aliasing; about s^2 times the rendering cost); 1 = point samples")
    ap.add_argument("--render-scale-frac", type=float, default=0.0,
                    help="fraction of the stills drawn and rendered larger and area-averaged down to the "
                         "crop (textures finer per pixel, as in real photographs); 0 keeps every seed's scene")
    ap.add_argument("--max-render-scale", type=float, default=2.0,
                    help="largest such render scale (uniform in [1, this])")
    ap.add_argument("--scenes3d-frac", type=float, default=0.0,
                    help="fraction of the stills that are 3D scenes with photographic textures and a "
                         "camera model (scv.scenes3d; needs the texture library); 0 keeps every seed's scene")
    ap.add_argument("--camera-frac", type=float, default=0.0,
                    help="fraction of layered stills recorded through the 3D scenes' camera model "
                         "(per-view exposure, white balance, vignetting, blur, Poisson-Gaussian "
                         "noise, JPEG) instead of the layered photometric changes")
    ap.add_argument("--scenes3d-yjitter-px", type=float, default=0.5,
                    help="largest vertical misalignment of the right view in the 3D scenes")
    ap.add_argument("--val3d-size", type=int, default=0,
                    help="held-out 3D scenes validated beside the layered ones (val3d_* in the log)")
    ap.add_argument("--long-iters", type=int, default=16,
                    help="iterations of a long-unroll still step (see --long-iters-frac)")
    ap.add_argument("--long-iters-frac", type=float, default=0.0,
                    help="fraction of still steps unrolled for --long-iters iterations instead of "
                         "the config's (the sequence loss covers every iteration)")
    ap.add_argument("--deep-frac", type=float, default=0.0,
                    help="fraction of still steps that also train a late warm start: from the answer, "
                         "8..--deep-max-iters iterations without gradient, then --warm-iters + 1 with "
                         "gradient and a sequence loss (weight --deep-weight)")
    ap.add_argument("--deep-max-iters", type=int, default=96)
    ap.add_argument("--deep-weight", type=float, default=1.0)
    ap.add_argument("--max-disp", type=float, default=None, help="default: the config's")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1 is fastest on the shared 2-core box: measured 0.6 s/step "
                         "vs 2-5 s with 2 threads while other jobs compile)")
    ap.add_argument("--workers", type=int, default=1, help="data worker processes")
    ap.add_argument("--val-minutes", type=float, default=4.0)
    ap.add_argument("--val-size", type=int, default=12)
    ap.add_argument("--ckpt-minutes", type=float, default=3.0)
    ap.add_argument("--log-every", type=int, default=25)
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None):
    args = build_parser().parse_args(argv)

    torch.set_num_threads(args.threads)
    cfg = preset(args.config)
    name = args.name or args.config
    run = RUNS / name
    run.mkdir(parents=True, exist_ok=True)
    ck_path, log_path = run / "ckpt.pt", run / "log.jsonl"
    if args.max_disp is None:
        args.max_disp = float(cfg.max_disparity_px)

    torch.manual_seed(args.seed)
    model = ScvStereo(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.wdecay)
    step, hours, best = 0, 0.0, {"epe": math.inf, "step": 0, "hours": 0.0, "model": None}
    if args.resume:
        ck = load_checkpoint(ck_path)
        if ck["config"] != cfg.to_dict():
            raise SystemExit(f"{ck_path} was trained with a different config: {ck['config']}")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step, hours = ck["step"], ck["hours"]
        ck_args = ck.get("args") or {}
        if args.anneal_start is None and ck_args.get("anneal_start") is not None:
            # A resumed run goes on with the decay it was started with.
            for k in ("anneal_start", "anneal_steps", "anneal_min_frac"):
                setattr(args, k, ck_args[k])
            print(f"continuing the lr decay from step {args.anneal_start} over {args.anneal_steps} steps")
        best = {"epe": ck.get("best_epe", math.inf), "step": ck.get("best_step", step),
                "hours": ck.get("best_hours", hours), "model": ck.get("best_model")}
        print(f"resumed {ck_path} at step {step} ({hours:.3f} h), best val EPE {best['epe']:.3f}")
        dropped = trim_log(log_path, step)
        if dropped:
            print(f"dropped {dropped} log records past the checkpoint's step {step} (they are redone)")
    elif ck_path.exists():
        raise SystemExit(f"{ck_path} exists; pass --resume to continue it or choose another --name")

    def log(rec):
        rec = {"time": time.time(), **rec}
        with open(log_path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    schedule = parse_schedule(args.schedule)
    ds = StepData(args, schedule)
    loader = torch.utils.data.DataLoader(
        torch.utils.data.Subset(ds, range(step, step + 10_000_000)), batch_size=None, shuffle=False,
        num_workers=args.workers, prefetch_factor=4 if args.workers else None,
        worker_init_fn=ignore_stop_signals,
        persistent_workers=False)
    val = validation_set(args.val_size, 128, 256, args.max_disp)
    val3d = validation_set3d(args.val3d_size, 128, 256, args.max_disp) if args.val3d_size else ()
    real = sdata.motorcycle()

    def checkpoint():
        save_checkpoint(ck_path, {
            "name": name, "config": cfg.to_dict(), "model": model.state_dict(),
            "optimizer": opt.state_dict(), "step": step, "hours": hours,
            "best_model": best["model"], "best_step": best["step"], "best_hours": best["hours"],
            "best_epe": best["epe"], "args": vars(args)})

    def run_val():
        nonlocal best
        t0 = time.time()
        res = validate(model, val, cfg.iters, real, val3d)
        log({"type": "val", "step": step, "hours": hours, **res, "val_seconds": time.time() - t0})
        if res["val_epe"] < best["epe"]:
            best = {"epe": res["val_epe"], "step": step, "hours": hours,
                    "model": {k: v.detach().clone() for k, v in model.state_dict().items()}}
        return res

    log({"type": "start", "step": step, "hours": hours, "params": count_params(model),
         "args": vars(args), "torch": torch.__version__})
    budget = args.minutes * 60.0
    # SIGTERM / SIGINT end the run after the current step, with the final validation and
    # checkpoint (a clean stop at any time; a second signal kills as usual).
    stop = {"requested": False}

    def request_stop(signum, _frame):
        if stop["requested"]:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
        stop["requested"] = True
        print(f"signal {signum}: stopping after this step", flush=True)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, request_stop)
    t_start = time.time()
    t_last = t_start
    last_ckpt = last_val = t_start
    if step == 0:
        run_val()
    pbar = None
    if not args.no_progress:
        from tqdm import tqdm
        pbar = tqdm(total=int(budget), unit="s", desc=name, dynamic_ncols=True,
                    bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt}s [{elapsed}<{remaining}] {postfix}")
    run_loss, run_n, last_val_res = 0.0, 0, {}
    model.train()
    it = iter(loader)
    while True:
        now = time.time()
        if (now - t_start >= budget or stop["requested"]
                or (args.max_steps is not None and step >= args.max_steps)):
            break
        batch = next(it)
        lr = learning_rate(args, step)
        for g in opt.param_groups:
            g["lr"] = lr
        frames = [to_t(f) for f in batch["frames"]]
        loss_total = 0.0
        state = None
        parts = {}
        cold_iters = cfg.iters
        if batch["kind"] == "still" and args.long_iters_frac > 0:
            # a fraction of the stills unrolls longer than inference does, so the update
            # converges to the answer instead of wandering past it (drawn from its own stream)
            if np.random.default_rng(sdata.train_seed(step) ^ 0x1075).random() < args.long_iters_frac:
                cold_iters = args.long_iters
        deep_free = 0
        if batch["kind"] == "still" and args.deep_frac > 0:
            rng_deep = np.random.default_rng(sdata.train_seed(step) ^ 0xDEE9)
            if rng_deep.random() < args.deep_frac:
                deep_free = int(rng_deep.integers(8, args.deep_max_iters + 1))
        for fi, fr in enumerate(frames):
            n_it = cold_iters if state is None else args.warm_iters
            kw = {} if state is None else {"init_disp": state[0], "init_hidden": state[1]}
            out = model(fr["left"], fr["right"], iters=n_it, return_volume=args.cv_weight > 0, **kw)
            l_seq = sequence_loss(out["disp_full"], fr["disp"], args.max_disp, beta_px=args.loss_beta)
            l = l_seq
            if args.cv_weight > 0:
                l_cv = cost_volume_ce(out["volume"], fr["disp"], args.max_disp, valid=fr["nonocc"])
                l = l + args.cv_weight * l_cv
                parts["cv"] = parts.get("cv", 0.0) + float(l_cv.detach())
            parts["seq"] = parts.get("seq", 0.0) + float(l_seq.detach())
            loss_total = loss_total + l / len(frames)
            if batch["kind"] == "seq":
                state = (out["disp"].detach(), out["hidden"].detach())
            elif deep_free:
                # A camera on a tripod after a long history: run the update on from the answer
                # without gradient, then warm-start iterations with it; their loss teaches the
                # operator to stay at the answer instead of wandering off it.
                with torch.no_grad():
                    far = model(fr["left"], fr["right"], iters=deep_free, upsample_all=False,
                                init_disp=out["disp"].detach(), init_hidden=out["hidden"].detach())
                late = model(fr["left"], fr["right"], iters=args.warm_iters + 1,
                             init_disp=far["disp"], init_hidden=far["hidden"])
                l_deep = sequence_loss(late["disp_full"], fr["disp"], args.max_disp,
                                       beta_px=args.loss_beta)
                loss_total = loss_total + args.deep_weight * l_deep
                parts["deep"] = parts.get("deep", 0.0) + float(l_deep.detach())
        opt.zero_grad(set_to_none=True)
        loss_total.backward()
        gn = torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip)
        if torch.isfinite(gn):
            opt.step()
        step += 1
        now = time.time()
        hours += (now - t_last) / 3600.0
        t_last = now
        run_loss += float(loss_total.detach())
        run_n += 1
        if step % args.log_every == 0:
            log({"type": "train", "step": step, "hours": hours, "loss": run_loss / run_n, "lr": lr,
                 "grad_norm": float(gn), "kind": batch["kind"],
                 "scale": float(model.cost.log_scale.detach().exp()), **{k: v / len(frames) for k, v in parts.items()}})
            run_loss, run_n = 0.0, 0
        if now - last_val >= args.val_minutes * 60:
            last_val_res = run_val()
            last_val = time.time()
        if now - last_ckpt >= args.ckpt_minutes * 60:
            checkpoint()
            last_ckpt = time.time()
        if pbar is not None:
            pbar.n = min(int(now - t_start), int(budget))
            post = {"step": step, "loss": f"{float(loss_total.detach()):.3f}"}
            if last_val_res:
                post["valEPE"] = f"{last_val_res['val_epe']:.2f}"
                post["realEPE"] = f"{last_val_res['real_epe']:.2f}"
            pbar.set_postfix(post, refresh=False)
            pbar.refresh()
    res = run_val()
    checkpoint()
    log({"type": "end", "step": step, "hours": hours, "best_step": best["step"], "best_epe": best["epe"]})
    if pbar is not None:
        pbar.close()
    print(f"done: step {step}, {hours:.3f} h trained, val EPE {res['val_epe']:.3f} "
          f"(best {best['epe']:.3f} at step {best['step']}), real EPE {res['real_epe']:.3f} "
          f"bad-2 {res['real_bad2']:.1f}%")


if __name__ == "__main__":
    main()
