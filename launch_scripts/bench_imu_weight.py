"""How much can the IMU factor's weight move a visual-inertial clip solve? (the leverage w^u has)

On held-out synthetic visual-inertial clips (the ablation's protocol: first pose fixed, ground-truth first
velocity), the network + DBA loop runs with w^u = 1 times each ``--scales`` value on every pair, and once with
the learned w^u. If the pose error hardly changes across orders of magnitude of the weight, the IMU and the
visual factors do not conflict on those clips, and a learned w^u has nothing there to learn from: stage 3
would need clips where vision misleads (blur, low texture) or the IMU does. Also reports the learned w^u's
mean and spread over pairs and iterations. Writes JSON.

    python launch_scripts/bench_imu_weight.py --weights checkpoints/stage2_320l/last.pt --clips 24 \\
        --out logs/imu_weight_stage2_320l.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from frontend.clip_solver import run_clip
from frontend.dba import DbaSettings
from frontend.evaluate_clips import free_pose_rotation_error_deg, settings_for_checkpoint, synthetic_clips
from frontend.train.losses import free_pose_translation_error
from frontend.train.trainer import load_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--clips", type=int, default=24)
    ap.add_argument("--fm", default="off", choices=("off", "fixed", "schedule", "learned"))
    ap.add_argument("--scales", default="0.01,0.1,1,10", help="comma-separated multiples of w^u = 1")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    scales = [float(x) for x in args.scales.split(",")]
    model, ck = load_model(args.weights)
    s = settings_for_checkpoint(ck, clips=args.clips, fm_mode=args.fm, imu_mode="learned")
    clips = synthetic_clips(s)
    runs = [(f"fixed_x{k:g}", "fixed", k) for k in scales] + [("learned", "learned", 1.0)]
    err = {name: [] for name, _, _ in runs}
    rot = {name: [] for name, _, _ in runs}
    wu_mean, wu_std = [], []
    with torch.no_grad():
        for c in tqdm(clips, desc="clips"):
            for name, mode, k in runs:
                res = run_clip(model, c.images, c.intr, c.G0, c.disps0, c.ii, c.jj, s.fixed_poses, s.iters,
                               fm_mode=s.fm_mode, imu=c.imu, imu_mode=mode, vel0=c.vel0, imu_weight_scale=k,
                               settings=DbaSettings(fm_gate_px=s.fm_gate_px))
                err[name].append(float(free_pose_translation_error(res.states[-1].G, c.G_gt, s.fixed_poses)))
                rot[name].append(free_pose_rotation_error_deg(res.states[-1].G, c.G_gt, s.fixed_poses))
                if mode == "learned":
                    wu = torch.stack([st.w_u for st in res.states])
                    wu_mean.append(float(wu.mean()))
                    wu_std.append(float(wu.std()))
    rows = [{"run": name, "imu_mode": mode, "weight_scale": k, "pose_err_final": float(np.mean(err[name])),
             "pose_err_final_median": float(np.median(err[name])), "rot_err_final_deg": float(np.mean(rot[name])),
             "per_clip_pose_err_final": err[name]} for name, mode, k in runs]
    for r in rows:
        print(f"{r['run']}: pose error {r['pose_err_final']:.4f} m mean, {r['pose_err_final_median']:.4f} m median, "
              f"rotation {r['rot_err_final_deg']:.3f} deg", flush=True)
    print(f"learned w^u: mean {np.mean(wu_mean):.3f}, spread within a clip {np.mean(wu_std):.3f}")
    summary = {"weights": args.weights, "step": ck.get("step"), "clips": len(clips), "fm_mode": s.fm_mode,
               "resolution": f"{s.width}x{s.height}", "iters": s.iters, "rows": rows,
               "learned_wu_mean": float(np.mean(wu_mean)), "learned_wu_spread_within_clip": float(np.mean(wu_std))}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
