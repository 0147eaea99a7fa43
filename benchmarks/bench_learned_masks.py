"""CPU (or CUDA) cost per frame of ``masks: sam2`` for SAM 2.1's four sizes, with random weights.

Random weights cost what the official ones cost (same architecture, same 1024-px input: SAM 2 resizes every
frame), so this needs no download. Each size: a checkpoint of a randomly initialised model is written to a
temporary folder, then the stage runs on a short synthetic clip through its whole path (JPEG frames,
init_state, prompts, propagation, output conversion); the figure is the stage's own ``ms_per_frame``
(propagation over all frames, model loading excluded) and its load time.

    .venv/bin/python benchmarks/bench_learned_masks.py --sizes t s b+ l --frames 4 --resolution 320x240
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["t", "s", "b+", "l"])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--resolution", default="320x240")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    import cv2
    import torch
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from flowkit.etl.prompts import ObjectPrompt, Prompts, ToolPrompt
    from flowkit.etl.stages.masks_sam2 import MasksSam2, MasksSam2Config, resolve_model_cfg

    torch.set_num_threads(args.threads)
    w, h = (int(x) for x in args.resolution.split("x"))
    frames = []
    for t in range(args.frames):
        img = np.full((h, w, 3), (120, 60, 50), np.uint8)
        cv2.circle(img, (w // 2 + 2 * t, h // 2), h // 6, (220, 120, 110), -1)
        cv2.rectangle(img, (int(0.75 * w), 0), (int(0.8 * w), h // 3), (150, 150, 150), -1)
        frames.append({"left": img, "right": img})
    prompts = Prompts(object=ObjectPrompt(points=((w / 2, h / 2),)),
                      tools=(ToolPrompt(name="psm1", jaw_tips=((0.76 * w, h / 3 - 2), (0.79 * w, h / 3 - 2)),
                                        jaw_base=(0.775 * w, h / 4)),), space="rectified")
    ctx = type("Ctx", (), {"episode": "bench", "prompts": prompts, "rect": None, "image_size": (w, h)})()
    rows = []
    for size in args.sizes:
        name = f"configs/sam2.1/sam2.1_hiera_{size}.yaml"
        with tempfile.TemporaryDirectory() as d:
            conf = OmegaConf.load(resolve_model_cfg(name))
            model = instantiate(conf.model, _recursive_=True)
            n_params = sum(p.numel() for p in model.parameters())
            ckpt = Path(d) / "random.pt"
            torch.save({"model": model.state_dict()}, ckpt)
            del model
            stage = MasksSam2(MasksSam2Config(checkpoint=str(ckpt), model_cfg=name, device=args.device))
            t0 = time.perf_counter()
            try:
                list(stage._run(ctx, prompts, iter(frames), ckpt, resolve_model_cfg(name), args.device))
                status = "ok"
            except Exception as e:  # noqa: BLE001 - random weights may give an empty frame-0 mask after the run
                status = type(e).__name__
            wall = time.perf_counter() - t0
            meta = stage._meta
        rows.append({"config": name, "params_M": round(n_params / 1e6, 1), "device": args.device,
                     "resolution": args.resolution, "frames": args.frames, "ms_per_frame": meta.get("ms_per_frame"),
                     "load_s": meta.get("load_s"), "wall_s": round(wall, 2), "status": status})
        print(json.dumps(rows[-1]), flush=True)
    print("| config | parameters (M) | device | ms per frame | load s |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['config']} | {r['params_M']} | {r['device']} | {r['ms_per_frame']} | {r['load_s']} |")


if __name__ == "__main__":
    main()
