"""How much can the IMU factor's weight move a visual-inertial clip solve? (the leverage w^u has)

On held-out synthetic visual-inertial clips (the ablation's protocol: first pose fixed, ground-truth first
velocity), the network + DBA loop runs with w^u = 1 times each ``--scales`` value on every pair, and once with
the learned w^u. If the pose error hardly changes across orders of magnitude of the weight, the IMU and the
visual factors do not conflict on those clips, and a learned w^u has nothing there to learn from: stage 3
would need clips where vision misleads (blur, low texture) or the IMU does. ``--imu-fault P`` gives each clip
one faulty IMU pair with probability P (:func:`frontend.train.data.with_imu_fault`, the training option
``imu_fault``), where the weight should matter; ``--vision-fault P`` instead degrades one free frame's
image (:mod:`frontend.train.vision_fault`: blur, under- or over-exposure), where vision misleads. Also
reports the learned w^u's mean and spread over pairs and iterations, and its final mean on the faulty pairs
(an IMU fault's pair, or the two pairs next to a degraded frame) against the sound ones. Writes JSON.

    python launch_scripts/bench_imu_weight.py --weights checkpoints/stage2_320l/last.pt --clips 24 \\
        --out logs/imu_weight_stage2_320l.json [--imu-fault 1 | --vision-fault 1]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from frontend.clip_solver import pair_edges, run_clip
from frontend.dba import DbaSettings
from frontend.evaluate_clips import free_pose_rotation_error_deg, settings_for_checkpoint, synthetic_clips
from frontend.net.update import IMU_WEIGHT_MAX
from frontend.train.losses import free_pose_translation_error
from frontend.train.trainer import load_model


ORACLE_FAULT_SCALE = 0.01  # the oracle run's default weight on the faulty pair (--oracle-scale)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--clips", type=int, default=24)
    ap.add_argument("--fm", default="off", choices=("off", "fixed", "schedule", "learned"))
    ap.add_argument("--scales", default="0.01,0.1,1,10", help="comma-separated multiples of w^u = 1")
    ap.add_argument("--imu-fault", type=float, default=0.0, help="probability of a faulty IMU pair per clip")
    ap.add_argument("--vision-fault", type=float, default=0.0,
                    help="probability of a degraded free frame per clip (blur, under- or over-exposure)")
    ap.add_argument("--oracle-scale", type=float, default=ORACLE_FAULT_SCALE,
                    help="--imu-fault: the weight of the faulty pair in the oracle run (the others at 1)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.imu_fault > 0 and args.vision_fault > 0:
        ap.error("--imu-fault and --vision-fault together would mix their faulty pairs: run one at a time")
    torch.set_num_threads(args.threads)
    scales = [float(x) for x in args.scales.split(",")]
    model, ck = load_model(args.weights)
    s = settings_for_checkpoint(ck, clips=args.clips, fm_mode=args.fm, imu_mode="learned", imu_fault=args.imu_fault,
                                vision_fault=args.vision_fault)
    clips = synthetic_clips(s)
    runs = [(f"fixed_x{k:g}", "fixed", k) for k in scales] + [("learned", "learned", 1.0)]
    if args.imu_fault > 0:  # what a w^u that found the faulty pair could reach: that pair down, the rest at 1
        runs.append((f"oracle_fault_x{args.oracle_scale:g}", "fixed", "oracle"))
    if args.vision_fault > 0:  # what a w^u that found a degraded frame could reach: its pairs at w^u's ceiling
        runs.append((f"oracle_vision_x{IMU_WEIGHT_MAX:g}", "fixed", "oracle_vision"))
    err = {name: [] for name, _, _ in runs}
    rot = {name: [] for name, _, _ in runs}
    wu_mean, wu_std, wu_faulty, wu_sound, fault_pairs, vision_faults = [], [], [], [], [], []
    with torch.no_grad():
        for c in tqdm(clips, desc="clips"):
            fault_pairs.append(c.imu_fault_pair)
            vision_faults.append(None if c.vision_fault_frame is None else [c.vision_fault_frame, c.vision_fault_mode])
            faulty_pairs = set() if c.imu_fault_pair is None else {c.imu_fault_pair}
            if c.vision_fault_frame is not None:  # the pairs into and out of the degraded frame
                faulty_pairs |= {p for p in (c.vision_fault_frame - 1, c.vision_fault_frame) if 0 <= p < c.G_gt.shape[0] - 1}
            for name, mode, k in runs:
                if k == "oracle":
                    k = torch.ones(c.G_gt.shape[0] - 1, dtype=torch.float64)
                    if c.imu_fault_pair is not None:
                        k[c.imu_fault_pair] = args.oracle_scale
                elif k == "oracle_vision":
                    k = torch.ones(c.G_gt.shape[0] - 1, dtype=torch.float64)
                    k[sorted(faulty_pairs)] = IMU_WEIGHT_MAX
                res = run_clip(model, c.images, c.intr, c.G0, c.disps0, c.ii, c.jj, s.fixed_poses, s.iters,
                               fm_mode=s.fm_mode, imu=c.imu, imu_mode=mode, vel0=c.vel0, imu_weight_scale=k,
                               settings=DbaSettings(fm_gate_px=s.fm_gate_px))
                err[name].append(float(free_pose_translation_error(res.states[-1].G, c.G_gt, s.fixed_poses)))
                rot[name].append(free_pose_rotation_error_deg(res.states[-1].G, c.G_gt, s.fixed_poses))
                if mode == "learned":
                    wu = torch.stack([st.w_u for st in res.states])
                    wu_mean.append(float(wu.mean()))
                    wu_std.append(float(wu.std()))
                    final = [float(res.states[-1].w_u[e]) for e in pair_edges(c.ii, c.jj, c.G_gt.shape[0])]
                    wu_faulty.extend(float(final[j]) for j in sorted(faulty_pairs))
                    wu_sound.extend(float(w) for j, w in enumerate(final) if j not in faulty_pairs)
    described = {"oracle": "faulty pair only", "oracle_vision": "pairs of the degraded frame only"}
    rows = [{"run": name, "imu_mode": mode, "weight_scale": described.get(k, k), "pose_err_final": float(np.mean(err[name])),
             "pose_err_final_median": float(np.median(err[name])), "rot_err_final_deg": float(np.mean(rot[name])),
             "per_clip_pose_err_final": err[name]} for name, mode, k in runs]
    for r in rows:
        print(f"{r['run']}: pose error {r['pose_err_final']:.4f} m mean, {r['pose_err_final_median']:.4f} m median, "
              f"rotation {r['rot_err_final_deg']:.3f} deg", flush=True)
    print(f"learned w^u: mean {np.mean(wu_mean):.3f}, spread within a clip {np.mean(wu_std):.3f}")
    faulty = float(np.mean(wu_faulty)) if wu_faulty else None
    if faulty is not None:
        print(f"learned w^u at the last iteration: {faulty:.3f} on the {len(wu_faulty)} faulty pairs, "
              f"{np.mean(wu_sound):.3f} on the sound ones")
    summary = {"weights": args.weights, "step": ck.get("step"), "clips": len(clips), "fm_mode": s.fm_mode,
               "imu_fault": args.imu_fault, "fault_pairs": fault_pairs,
               "vision_fault": args.vision_fault, "vision_fault_frames": vision_faults,
               "resolution": f"{s.width}x{s.height}", "iters": s.iters, "rows": rows,
               "learned_wu_mean": float(np.mean(wu_mean)), "learned_wu_spread_within_clip": float(np.mean(wu_std)),
               "learned_wu_final_faulty_pairs": faulty, "learned_wu_final_sound_pairs": float(np.mean(wu_sound))}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
