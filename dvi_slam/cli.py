"""``dvi-slam`` command line: synth, info, eval, run, demo, train, eval-clips, eval-rotation, confidence.

Each subcommand module is imported only when it runs, so ``dvi-slam info`` never loads torch.
Exit codes: 0 success, 2 bad input (a DataError: file and line are printed), 1 anything else.
"""

from __future__ import annotations

import argparse
import json
import math
import logging
import signal
import sys
from pathlib import Path

from dvi_common.errors import DataError
from frontend.brightness import BRIGHTNESS_MODES
from frontend.shipped_weights import (AVERAGED_KEY, SHIPPED, SHIPPED_SOURCE, UNTRAINED, describe_weights, is_shipped,
                                      weights_arg)

from .learned_options import WEIGHTS_HELP, add_learned_run_options
from .resolution import parse_resolution

EXIT_BAD_INPUT = 2
CLASSIC_RESOLUTION = (376, 240)  # the classic frontend's pixel thresholds are tuned for this size
DVI_RESOLUTION = (160, 96)  # the default network's training size (configs/train_cpu.yaml)
DVI_RUN_SCALE = 2  # the learned run's size over its network's training size, for narrow networks (below)
DVI_RUN_SCALE_BELOW_WIDTH = 320
"""Unless ``--resolution`` is given, the learned system runs at twice its network's training size when the
network was trained narrower than 320 pixels (320x192 for a network trained at 160x96), else at the training
size itself (a network trained at 320x192 runs at 320x192, not 640x384). The rule jumps at the threshold (a
312-wide network runs 624 wide, a 320-wide one 320 wide): it is about cell angle, not a size to reach.
The network is convolutional and the keyframe rule keeps the flow between keyframes inside its training
range (about a grid pixel) at any size, while a grid pixel is half the angle at twice the size: at 160x96 one
cell spans about 5 degrees, too coarse to see the gyro bias's tilt drift before gravity leaks into the speed.
Measured on the replayed MH_03 flight (first 40 s, mono + IMU): ATE 159 m at 160x96, 0.72 m at 320x192; on
the synthetic sequences and the EuRoC excerpt see the README."""


def dvi_run_resolution(train_width: int, train_height: int) -> tuple[int, int]:
    """Default (width, height) of a learned run for a network trained at ``train_width x train_height``."""
    scale = DVI_RUN_SCALE if train_width < DVI_RUN_SCALE_BELOW_WIDTH else 1
    return scale * train_width, scale * train_height


def cmd_synth(args: argparse.Namespace) -> int:
    from dvi_common.synth.asl_writer import write_asl
    from dvi_common.synth.generator import DEFAULT_DURATION_S, FLIGHT_Z_M, SynthConfig, flight_shape_problem

    if args.width <= 0 or args.height <= 0 or (args.duration is not None
                                                and not (math.isfinite(args.duration) and args.duration > 0)):
        raise DataError("width, height and duration must be positive")
    # a replay runs the whole recording unless told otherwise; a random flight lasts the default
    duration = args.duration if args.duration is not None or args.replay else DEFAULT_DURATION_S
    shape = {}
    if args.flight_z is not None:
        shape["flight_z"] = tuple(args.flight_z)
    if args.camera_pitch:
        shape["camera_pitch"] = math.radians(args.camera_pitch)
    if shape and args.replay:
        raise DataError("--flight-z and --camera-pitch shape random flights; a replay flies its recording")
    problem = flight_shape_problem(shape.get("flight_z", FLIGHT_Z_M), shape.get("camera_pitch", 0.0))
    if problem:
        raise DataError(problem)
    cfg = SynthConfig(seed=args.seed, duration=duration, motion=args.motion, stereo=args.stereo,
                      width=args.width, height=args.height, replay=args.replay, replay_camera=args.replay_camera,
                      **shape)
    mav0 = write_asl(cfg, args.out, workers=args.workers, progress=not args.quiet)
    print(f"wrote {mav0}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from dvi_common.data.open import open_sequence

    seq = open_sequence(args.dataset, stereo=not args.mono, resolution=args.resolution)
    info = seq.info()
    if args.json:
        print(json.dumps(info))
    else:
        for k, v in info.items():
            print(f"{k:>18}: {v}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from dvi_common.evaluation import evaluate, load_trajectory
    from dvi_common.plotting import plot_trajectories

    est = load_trajectory(args.est)
    gt = load_trajectory(args.gt)
    res = evaluate(est, gt, align=args.align, max_diff=args.max_diff)
    plot = Path(args.plot) if args.plot else Path(args.est).with_suffix(".png")
    if not args.no_plot:
        plot_trajectories(res, plot, title=f"{Path(args.est).name} vs {Path(args.gt).name} ({args.align})")
    out = res.to_dict()
    if not args.no_plot:
        out["plot"] = str(plot)
    if args.json:
        print(json.dumps(out))
    else:
        yaw = (f"{res.yaw_rmse_deg:.2f} deg" if math.isfinite(res.yaw_rmse_deg)
               else "n/a (the positions do not fix the heading)")
        print(f"ATE RMSE ({args.align}): {res.ate_rmse:.4f} m   RPE trans RMSE: {res.rpe_trans_rmse:.4f} m   "
              f"RPE rot RMSE: {res.rpe_rot_rmse_deg:.2f} deg   yaw RMSE: {yaw}   "
              f"matched: {res.n_matched}" + ("" if args.no_plot else f"   plot: {plot}"))
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from frontend.net.config import net_config_from
    from frontend.train.trainer import Trainer, apply_overrides, load_config_file, train_config_from

    net_d, train_d = load_config_file(args.config)
    train_d = apply_overrides(train_d, args.set)
    net_d = apply_overrides(net_d, args.net_set)
    tcfg = train_config_from(train_d, stage=args.stage, steps=args.steps, threads=args.threads,
                             init_from=args.init_from, trainable_from=args.trainable_from, base_seed=args.seed,
                             metric_after=args.metric_after,
                             device=args.device, data=args.data, state_noise=args.state_noise, lr=args.lr,
                             ema_decay=args.ema_decay)
    trainer = Trainer(args.out, tcfg, net_config_from(net_d))
    # SIGTERM, SIGHUP and SIGINT finish the step in progress, write the checkpoint and stop (every rank of a
    # distributed run together). SIGINT too: a job started in the background of a non-interactive shell
    # ignores it otherwise. Repeated signals change nothing (torchrun forwards a Ctrl-C a second time); to
    # stop at once, SIGKILL: last.pt then holds the last periodic checkpoint.
    def stop(signum, _frame):
        if not trainer.stop_requested:
            logging.getLogger(__name__).warning("signal %d: stopping after this step", signum)
        trainer.request_stop()

    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
        signal.signal(sig, stop)
    step = trainer.run(max_seconds=args.max_seconds, progress=not args.quiet)
    if trainer.dist.enabled:
        import torch.distributed as dist

        dist.barrier()  # every rank done (rank 0's last checkpoint written) before the group is torn down
        trainer.release_distributed()
        dist.destroy_process_group()
        if not trainer.dist.is_main:
            return 0
    if not args.no_plot:
        from frontend.train.plots import plot_training_log

        plot_training_log(Path(args.out) / "log.csv", Path(args.out) / "loss.png")
    print(f"stage {tcfg.stage}: step {step} of {tcfg.steps}; checkpoint {Path(args.out) / 'last.pt'}")
    return 0


def _network_and_clip_settings(args: argparse.Namespace, values: dict):
    """(model, checkpoint dict or None, ClipEvalSettings from ``values``): the checkpoint ``--weights`` (its
    weight average unless ``--raw-weights``) at its training size, or an untrained network (torch seed 0)."""
    import torch

    from frontend.evaluate_clips import ClipEvalSettings, settings_for_checkpoint
    from frontend.net.model import DVINet
    from frontend.train.trainer import load_model

    if args.weights:
        if args.raw_weights and is_shipped(args.weights):
            raise DataError(f"--raw-weights: the packaged weights keep only the weight average; give --weights "
                            f"{SHIPPED_SOURCE} (in the repository) for the raw ones")
        model, ck = load_model(args.weights, averaged=not args.raw_weights)
        return model, ck, settings_for_checkpoint(ck, **values)
    torch.manual_seed(0)
    return DVINet().eval(), None, ClipEvalSettings(**values)


def cmd_eval_clips(args: argparse.Namespace) -> int:
    from frontend.evaluate_clips import dataset_clips, evaluate_clips, synthetic_clips
    from frontend.net.model import ENCODER_STRIDE
    from frontend.train.data import HELD_OUT_SEED_START, VALIDATION_SEED_START
    from frontend.train.weight_average import EMA_KEY

    from .resolution import stride_error

    bad_size = stride_error(args.resolution, ENCODER_STRIDE) if args.resolution is not None else None
    if bad_size:
        raise DataError(f"eval-clips: {bad_size}")
    if args.variety != "standard" and args.dataset != "synthetic":
        raise DataError("eval-clips: --variety shapes synthetic clips; a dataset folder has its own worlds")
    if args.vision_fault and args.dataset != "synthetic":
        raise DataError("eval-clips: --vision-fault degrades synthetic clips' frames; a dataset folder has its own")
    if not 0.0 <= args.vision_fault <= 1.0:
        raise DataError(f"eval-clips: --vision-fault is a probability in [0, 1], got {args.vision_fault}")
    if args.imu_bias != "auto" and (args.imu == "off" or args.dataset == "synthetic"):
        raise DataError("eval-clips: --imu-bias is for dataset clips with --imu (synthetic clips preintegrate from zero bias, as in training)")
    values = dict(clips=args.clips, iters=args.iters, fm_mode=args.fm, frame_step=args.frame_step, imu_mode=args.imu,
                  variety=args.variety, imu_bias=args.imu_bias, brightness=args.brightness,
                  vision_fault=args.vision_fault)
    if args.fm_gate_px is not None:
        values["fm_gate_px"] = args.fm_gate_px
    model, ck, s = _network_and_clip_settings(args, values)
    if args.edge_radius is not None:
        s.edge_radius = args.edge_radius
    if args.resolution is not None:
        s.width, s.height = args.resolution
    seed0 = VALIDATION_SEED_START if args.split == "validation" else HELD_OUT_SEED_START
    clips = synthetic_clips(s, seed0) if args.dataset == "synthetic" else dataset_clips(args.dataset, s)
    res = evaluate_clips(model, clips, s, device=args.device)
    res["weights"] = describe_weights(args.weights)
    res["step"] = ck.get("step") if args.weights else None  # the checkpoint's training step (files move on)
    res["averaged"] = bool(args.weights and not args.raw_weights
                           and (ck.get(EMA_KEY) is not None or ck.get(AVERAGED_KEY, False)))
    res["dataset"] = args.dataset
    res["resolution"] = f"{s.width}x{s.height}"
    if args.imu != "off" and args.dataset != "synthetic":
        res["imu_bias"] = args.imu_bias
    if args.dataset != "synthetic":
        res["brightness"], res["brightness_band"] = args.brightness, list(s.brightness_band)
    if args.dataset == "synthetic":
        res["split"], res["first_seed"], res["variety"] = args.split, seed0, args.variety
        res["vision_fault"] = args.vision_fault
        res["vision_fault_frames"] = [None if c.vision_fault_frame is None else [c.vision_fault_frame, c.vision_fault_mode]
                                      for c in clips]
    if args.json:
        print(json.dumps(res))
    else:
        print("\n".join(f"{k:>22}: {v}" for k, v in res.items() if k != "per_clip"))
        for k, row in enumerate(res["per_clip"]):
            print(f"{'clip ' + str(k):>22}: " + ", ".join(f"{a} {b:.3f}" for a, b in row.items()))
    return 0


def cmd_eval_rotation(args: argparse.Namespace) -> int:
    from frontend.evaluate_clips import evaluate_clips
    from frontend.net.model import ENCODER_STRIDE
    from frontend.rotation_clips import ROTATION_FLOW_GRID_PX, VIRTUAL_HFOV_DEG, rotation_clips
    from frontend.train.data import HELD_OUT_SEED_START

    from .resolution import stride_error

    if args.clips < 1:
        raise DataError("eval-rotation: --clips must be at least 1")
    bad_size = stride_error(args.resolution, ENCODER_STRIDE) if args.resolution is not None else None
    if bad_size:
        raise DataError(f"eval-rotation: {bad_size}")
    if args.single_frame and args.source == "synthetic":
        raise DataError("eval-rotation: --single-frame is for recordings (rendered views each get their own noise)")
    flow_range = tuple(args.flow_range or ROTATION_FLOW_GRID_PX)
    hfov = VIRTUAL_HFOV_DEG if args.hfov_deg is None else args.hfov_deg
    if not 0 < hfov < 180:
        raise DataError(f"eval-rotation: --hfov-deg must be inside (0, 180), got {hfov:g}")
    values = dict(clips=args.clips, iters=args.iters, fm_mode=args.fm, brightness=args.brightness)
    model, ck, s = _network_and_clip_settings(args, values)
    if args.resolution is not None:
        s.width, s.height = args.resolution
    try:
        clips, motions = rotation_clips(args.source, args.clips, s.width, s.height, seed=args.seed,
                                        flow_range=flow_range, frame_step=args.frame_step,
                                        single_frame=args.single_frame, hfov_deg=hfov,
                                        n_fixed=s.n_fixed, edge_radius=s.edge_radius, gain_band=s.gain_band)
    except ValueError as exc:
        raise DataError(f"eval-rotation: {exc}") from exc
    res = evaluate_clips(model, [c.tensors for c in clips], s, device=args.device)
    # the two fixed poses share one centre, so a clip has no scale: its translation error means nothing
    for key in [k for k in res if k.startswith("pose_err")]:
        del res[key]
    for row in res["per_clip"]:
        row.pop("pose_err_init"), row.pop("pose_err_final")
    for row, c, m in zip(res["per_clip"], clips, motions):
        row.update(step_deg=c.step_deg, mean_flow_px=c.mean_flow_px)
        if m is not None:
            row.update(source_motion_m=m[0], source_motion_deg=m[1])
    res.update(source=args.source, weights=describe_weights(args.weights),
               step=ck.get("step") if args.weights else None,
               resolution=f"{s.width}x{s.height}", virtual_hfov_deg=hfov, seed=args.seed,
               flow_range_grid_px=list(flow_range), single_frame=args.single_frame, brightness=args.brightness,
               brightness_band=list(s.brightness_band),
               frame_step=None if args.single_frame or args.source == "synthetic" else args.frame_step)
    if args.source == "synthetic":
        res["first_seed"] = HELD_OUT_SEED_START
    if args.json:
        print(json.dumps(res))
    else:
        print("\n".join(f"{k:>22}: {v}" for k, v in res.items() if k != "per_clip"))
    return 0


def cmd_export_onnx(args: argparse.Namespace) -> int:
    """Export a checkpoint's encoders and update operator to ONNX (for ``run --system dvi --onnx DIR``)."""
    from frontend.onnx_runtime import export_onnx
    from frontend.train.trainer import load_model

    if args.weights is None:
        raise DataError(f"export-onnx: --weights {UNTRAINED} has nothing to export; give a checkpoint")
    model, ck = load_model(args.weights)
    tc = ck.get("train_config", {})
    enc, upd = export_onnx(model, args.out, tc.get("height", DVI_RESOLUTION[1]), tc.get("width", DVI_RESOLUTION[0]))
    print(f"wrote {enc} and {upd}")
    return 0


def cmd_confidence(args: argparse.Namespace) -> int:
    import torch

    from frontend.clip_solver import run_clip
    from frontend.confidence_plots import confidence_summary, mean_confidence_summary, write_confidence_report
    from frontend.evaluate_clips import dataset_clips, synthetic_clips
    from frontend.factor_information import feature_metric_information_share
    from frontend.train.data import HELD_OUT_SEED_START, VALIDATION_SEED_START

    if args.clips < 1:
        raise SystemExit("--clips must be at least 1")
    values = dict(clips=args.clips, iters=args.iters, fm_mode="learned")
    model, ck, s = _network_and_clip_settings(args, values)
    seed0 = VALIDATION_SEED_START if args.split == "validation" else HELD_OUT_SEED_START
    clips = synthetic_clips(s, seed0) if args.dataset == "synthetic" else dataset_clips(args.dataset, s)
    summaries = []
    with torch.no_grad():
        for k, clip in enumerate(clips):
            res = run_clip(model, clip.images, clip.intr, clip.G0, clip.disps0, clip.ii, clip.jj, s.n_fixed,
                           s.iters, fm_mode="learned")
            if k == 0:  # the maps are of the first clip; the curve is the mean over all of them
                first = res, clip.images[0, 0].numpy()
            share = feature_metric_information_share(res, clip.G0, clip.disps0, clip.intr, clip.ii, clip.jj,
                                                     s.n_fixed)
            summaries.append({**confidence_summary(res), **share})
    source = {"dataset": args.dataset, "weights": describe_weights(args.weights), "clips": len(summaries)}
    if args.dataset == "synthetic":
        source.update(split=args.split, first_seed=seed0)
    summary = {**source, **mean_confidence_summary(summaries)}
    out = write_confidence_report(first[0], first[1], args.out, summary=summary)
    print(json.dumps({"out": str(out), **summary}))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from dvi_common.data.open import open_sequence

    from .run import RunFailed, RunOptions, clear_outputs, evaluate_run, launch, run_sequential

    if args.system == "dvi":
        args.sensors = args.sensors or "mono-imu"
        return _run_dvi(args)
    args.sensors = args.sensors or "stereo-imu"
    if args.sensors not in ("stereo-imu", "mono-imu"):
        raise DataError(f"the classic system runs stereo-imu or mono-imu (got {args.sensors})", args.dataset)
    resolution = args.resolution or CLASSIC_RESOLUTION
    opt = RunOptions(system=args.system, sensors=args.sensors, solver=args.solver, window=args.window,
                     resolution=resolution, timeout_s=args.timeout, max_frames=args.max_frames,
                     realtime=args.realtime, zero_motion=args.zero_motion)
    seq = open_sequence(args.dataset, stereo=args.sensors == "stereo-imu", resolution=resolution)
    if seq.imu is None or seq.imu_noise is None:
        raise DataError("the classic system needs IMU data and its noise parameters (imu0/sensor.yaml)",
                        args.dataset)
    if args.sensors == "stereo-imu" and len(seq.cameras) < 2:
        raise DataError("stereo-imu needs two cameras; use --sensors mono-imu", args.dataset)
    if len(seq) == 0 or (args.max_frames is not None and args.max_frames < 1):
        raise DataError("no frames to run on", args.dataset)
    out = Path(args.out)
    clear_outputs(out)
    # a SIGTERM / SIGHUP to this process must still stop the children (the finally blocks do that)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda *_: sys.exit(143))
    try:
        timing = run_sequential(seq, out, opt) if args.sequential else launch(args.dataset, out, opt)
    except RunFailed as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.code if exc.code == EXIT_BAD_INPUT else 1
    return _report_run(args, evaluate_run(seq, out, opt, timing, args.sequential), out)


def _report_run(args: argparse.Namespace, metrics: dict, out: Path) -> int:
    """Print a finished run's metrics (a line, or JSON); exit code 1 if it produced no pose."""
    if metrics["frames"] == 0:
        print(f"error: the {args.system} backend wrote no poses (see {out})", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(metrics))
    else:
        ate = metrics.get("ate_rmse")
        print(f"{args.system} {args.sensors} {args.solver}: {metrics['frames']} frames, {metrics['keyframes']} "
              f"keyframes, ATE {'n/a' if ate is None else f'{ate:.4f} m'}, RTF {metrics['rtf']}; outputs in {out}")
    return 0


def _run_dvi(args: argparse.Namespace) -> int:
    """``run --system dvi``: the learned frontend + dense GTSAM backend (mono + IMU)."""
    from dvi_common.data.open import open_sequence

    from frontend.net.model import ENCODER_STRIDE
    from frontend.onnx_runtime import ENCODER_FILE, UPDATE_FILE

    from .dvi_run import check_sensors, load_network, resolve_precision, run_dvi_sequential
    from .resolution import stride_error
    from .run import RunFailed, RunOptions, clear_outputs, evaluate_run, launch

    precision = resolve_precision(args.precision, args.onnx)  # before any process starts; metrics record it
    _, train_cfg = load_network(args.weights) if args.weights else (None, {})
    resolution = args.resolution or dvi_run_resolution(train_cfg.get("width", DVI_RESOLUTION[0]),
                                                       train_cfg.get("height", DVI_RESOLUTION[1]))
    if bad_size := stride_error(resolution, ENCODER_STRIDE):
        raise DataError(f"run: {bad_size}")
    if args.onnx:  # checked before any process starts
        missing = [f for f in (ENCODER_FILE, UPDATE_FILE) if not (Path(args.onnx) / f).is_file()]
        if missing:
            raise DataError(f"--onnx {args.onnx}: no {' or '.join(missing)} there (write them with dvi-slam "
                            "export-onnx)")
    seq = open_sequence(args.dataset, stereo=args.sensors.startswith("stereo"), resolution=resolution)
    check_sensors(seq, args.sensors, args.dataset)
    if len(seq) == 0 or (args.max_frames is not None and args.max_frames < 1):
        raise DataError("no frames to run on", args.dataset)
    out = Path(args.out)
    clear_outputs(out)
    opt = RunOptions(system="dvi", sensors=args.sensors, solver=args.solver, window=args.window, resolution=resolution,
                     timeout_s=args.timeout, max_frames=args.max_frames, realtime=args.realtime,
                     weights=args.weights, iterations=args.iterations, onnx=args.onnx,
                     global_iterations=args.global_iterations, zero_motion=args.zero_motion, precision=precision,
                     keyframe_flow=args.keyframe_flow, brightness=args.brightness)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda *_: sys.exit(143))
    try:
        if args.sequential:
            timing = run_dvi_sequential(seq, out, args.weights, window=args.window, iterations=args.iterations,
                                        max_frames=args.max_frames, sensors=args.sensors, onnx_dir=args.onnx,
                                        global_iterations=args.global_iterations, solver=args.solver,
                                        zero_motion=args.zero_motion, precision=precision,
                                        keyframe_flow=args.keyframe_flow, brightness=args.brightness)
        else:
            timing = launch(args.dataset, out, opt)
    except RunFailed as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.code if exc.code == EXIT_BAD_INPUT else 1
    metrics = evaluate_run(seq, out, opt, timing, args.sequential)
    metrics["weights"] = describe_weights(args.weights)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return _report_run(args, metrics, out)


def cmd_demo(args: argparse.Namespace) -> int:
    """Generate the built-in synthetic sequence (once) and run the classic (default) or the learned system."""
    from .resolution import resolution_text

    out = Path(args.out)
    seq_dir = out / f"synth_seed{args.seed}_{args.motion}"
    if not (seq_dir / "mav0").is_dir():
        # both steps take their options from their own parsers, so the defaults (and options added later) hold
        rc = cmd_synth(build_parser().parse_args(["synth", str(seq_dir), "--seed", str(args.seed), "--duration",
                                                  str(args.duration), "--motion", args.motion, "--stereo",
                                                  "--width", "376", "--height", "240", "--quiet"]))
        if rc:
            return rc
    if args.system == "dvi":
        sensors = args.sensors or "mono-imu"
        argv = ["--system", "dvi", "--window", "8", "--out", str(out / f"run_dvi_{sensors}_{args.solver}")]
        argv += ["--weights", args.weights or UNTRAINED]  # resolved by the parser: a path, or None (untrained)
        argv += ["--resolution", resolution_text(args.resolution)] if args.resolution else []
        argv += ["--precision", args.precision]
        argv += ["--keyframe-flow", str(args.keyframe_flow)] if args.keyframe_flow is not None else []
    else:
        sensors = args.sensors or "stereo-imu"
        argv = ["--system", "classic", "--resolution", "376x240", "--out", str(out / f"run_{sensors}_{args.solver}")]
    argv += ["--sensors", sensors, "--solver", args.solver] + (["--json"] if args.json else [])
    return cmd_run(build_parser().parse_args(["run", str(seq_dir), *argv]))


WORLD_VARIETY_NAMES = ("standard", "wide")  # dvi_common.synth.generator.WORLD_VARIETIES (not imported: cheap --help)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dvi-slam", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="generate a synthetic visual-inertial sequence (EuRoC ASL + depth)")
    s.add_argument("out", help="output folder (mav0/ is created inside)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--duration", type=float, default=None,
                   help="seconds (default 30; a replay: the whole recording)")
    s.add_argument("--motion", choices=["slow", "fast"], default="slow", help="random flights only")
    s.add_argument("--replay", default=None, metavar="RECORDING",
                   help="fly a recorded trajectory instead: an ASL folder with imu0 and ground truth (e.g. "
                        "../shared/data/euroc_MH_03_imu_gt); its real IMU is written, the images are rendered "
                        "in a random room around the flight (--seed); --stereo adds our synthetic cam1 "
                        "(0.11 m baseline), not the recording's")
    s.add_argument("--replay-camera", default=None, metavar="SENSOR_YAML",
                   help="cam0 sensor.yaml of the recording's rig when the recording has no cam0 folder")
    s.add_argument("--stereo", action="store_true", help="also render cam1")
    s.add_argument("--flight-z", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                   help="random flights: heights over the floor, m (default 0.9 1.9)")
    s.add_argument("--camera-pitch", type=float, default=0.0, metavar="DEG",
                   help="random flights: cam0's mount pitched down by this many degrees (default 0: level)")
    s.add_argument("--width", type=int, default=376)
    s.add_argument("--height", type=int, default=240)
    s.add_argument("--workers", type=int, default=None, help="render processes (default: all CPUs)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_synth)

    i = sub.add_parser("info", help="summarise a dataset (EuRoC ASL, TartanAir, TUM RGB-D)")
    i.add_argument("dataset")
    i.add_argument("--json", action="store_true", help="one JSON object on stdout")
    i.add_argument("--mono", action="store_true", help="read the first camera only")
    i.add_argument("--resolution", type=parse_resolution, default=None, help="WxH to resize to, e.g. 376x240")
    i.set_defaults(func=cmd_info)

    e = sub.add_parser("eval", help="ATE / RPE of a trajectory against ground truth (evo)")
    e.add_argument("est", help="estimated trajectory (TUM file)")
    e.add_argument("gt", help="ground truth: TUM file or dataset folder")
    e.add_argument("--align", choices=["se3", "sim3", "none"], default="se3")
    e.add_argument("--max-diff", type=float, default=0.02, help="timestamp association tolerance (s)")
    e.add_argument("--plot", default=None, help="PNG path (default: EST with .png)")
    e.add_argument("--no-plot", action="store_true")
    e.add_argument("--json", action="store_true", help="one JSON object on stdout")
    e.set_defaults(func=cmd_eval)
    r = sub.add_parser("run", help="run a SLAM system on a dataset (player, frontend, backend processes)")
    r.add_argument("dataset")
    r.add_argument("--system", choices=["classic", "dvi"], default="classic",
                   help="classic (KLT + smart factors) or dvi (learned frontend + dense GTSAM factors)")
    add_learned_run_options(r)
    r.add_argument("--sensors", choices=["stereo-imu", "mono-imu", "stereo", "mono", "rgbd", "rgbd-imu"], default=None,
                   help="classic: stereo-imu (default) | mono-imu; dvi: mono-imu (default) | stereo-imu | stereo | "
                        "mono | rgbd | rgbd-imu")
    r.add_argument("--solver", choices=["isam2", "lm"], default="isam2")
    r.add_argument("--window", type=int, default=10, help="keyframes in the sliding window")
    r.add_argument("--no-zero-motion", dest="zero_motion", action="store_false",
                   help="no zero-motion updates (no-motion and zero-velocity factors while the body stands still)")
    r.add_argument("--resolution", type=parse_resolution, default=None,
                   help="WxH (default: 376x240 for classic, twice the network's training size for dvi)")
    r.add_argument("--out", required=True, help="folder for trajectory.tum, metrics.json, plot, logs")
    r.add_argument("--sequential", action="store_true", help="one process, one thread (deterministic)")
    r.add_argument("--realtime", type=float, default=0.0, help="playback speed (0: as fast as consumed)")
    r.add_argument("--max-frames", type=int, default=None)
    r.add_argument("--timeout", type=float, default=1800.0, help="abort the run after this many seconds")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_run)

    d = sub.add_parser("demo", help="generate the built-in synthetic sequence and run a system on it")
    d.add_argument("--out", default="out/demo")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--duration", type=float, default=30.0)
    d.add_argument("--motion", choices=["slow", "fast"], default="slow")
    d.add_argument("--system", choices=["classic", "dvi"], default="classic")
    d.add_argument("--sensors", choices=["stereo-imu", "mono-imu", "stereo", "mono"], default=None,
                   help="default: stereo-imu (classic), mono-imu (dvi)")
    d.add_argument("--solver", choices=["isam2", "lm"], default="isam2")
    d.add_argument("--resolution", type=parse_resolution, default=None,
                   help="dvi: WxH the network runs at (default: twice its training size)")
    add_learned_run_options(d, ("weights", "precision", "keyframe_flow"))
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=cmd_demo)

    c = sub.add_parser("eval-clips", help="network + DBA mirror on 7-frame clips with ground truth")
    c.add_argument("dataset", help="dataset folder, or 'synthetic' for held-out generator seeds")
    c.add_argument("--weights", type=weights_arg, default=SHIPPED, help=WEIGHTS_HELP.removeprefix("dvi: "))
    c.add_argument("--clips", type=int, default=8)
    c.add_argument("--iters", type=int, default=15)
    c.add_argument("--frame-step", type=int, default=2, help="dataset frames between clip frames")
    c.add_argument("--fm", choices=["off", "fixed", "schedule", "learned"], default="off",
                   help="feature-metric factor")
    c.add_argument("--fm-gate-px", type=float, default=None,
                   help="basin (full-resolution px) of the feature-metric factor's gate on the re-projection "
                        "misfit; 0 turns the gate off (default: frontend.dba.FM_BASIN_PX)")
    c.add_argument("--imu", choices=["off", "fixed", "learned"], default="off",
                   help="IMU factor (first pose fixed instead of two)")
    c.add_argument("--imu-bias", choices=["auto", "estimate", "zero"], default="auto",
                   help="dataset clips with --imu: the bias they preintegrate at. auto: the ground truth's "
                        "(EuRoC has it), else zero (a calibrated IMU); estimate: without one in the ground "
                        "truth, the gyro bias from the ground-truth rotation; zero: always zero")
    c.add_argument("--brightness", choices=BRIGHTNESS_MODES, default="auto",
                   help="dataset clips: auto scales each clip by one gain that brings its first frame into the "
                        "brightness band the network was trained on, as a learned run does; off: as recorded")
    c.add_argument("--json", action="store_true")
    c.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda[:k]")
    c.add_argument("--resolution", type=parse_resolution, default=None,
                   help="WxH of the clips (a multiple of 8); default: the checkpoint's training size")
    c.add_argument("--edge-radius", type=int, default=None,
                   help="clip graph: edges between frames at most this far apart (default: as trained)")
    c.add_argument("--raw-weights", action="store_true",
                   help="run the checkpoint's raw weights, not its weight average (when it has one)")
    c.add_argument("--split", choices=["held-out", "validation"], default="held-out",
                   help="synthetic seeds: held-out (from 10,000,000: report these) or validation (from "
                        "5,000,000: for choosing between checkpoints); neither is ever trained on")
    c.add_argument("--variety", choices=WORLD_VARIETY_NAMES, default="standard",
                   help="synthetic clips: the world family (wide adds low passes over the floor, a camera "
                        "pitched down and larger rooms; training option world_variety)")
    c.add_argument("--vision-fault", type=float, default=0.0,
                   help="synthetic clips: probability that one free frame is degraded (motion blur, under- or "
                        "over-exposure; training option vision_fault)")
    c.set_defaults(func=cmd_eval_clips)

    o = sub.add_parser("eval-rotation", help="network + DBA mirror on pure-rotation clips of real (or rendered) "
                                             "images: exact flow and poses without depth")
    o.add_argument("source", help="EuRoC ASL folder whose camera stands still (e.g. the shipped V1_01 excerpt; "
                                  "see --single-frame), or 'synthetic' for views rendered in held-out worlds")
    o.add_argument("--weights", type=weights_arg, default=SHIPPED, help=WEIGHTS_HELP.removeprefix("dvi: "))
    o.add_argument("--clips", type=int, default=8)
    o.add_argument("--iters", type=int, default=15)
    o.add_argument("--seed", type=int, default=0, help="draws the rotations: the same seed pairs two sources' clips")
    o.add_argument("--flow-range", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                   help="mean flow between consecutive views, grid px (8 px at the clip size; default: "
                        "frontend.rotation_clips.ROTATION_FLOW_GRID_PX, 1-3)")
    o.add_argument("--hfov-deg", type=float, default=None,
                   help="the virtual camera's horizontal field of view, narrower than the source's so the "
                        "rotated views stay inside it (default: frontend.rotation_clips.VIRTUAL_HFOV_DEG, 52)")
    o.add_argument("--frame-step", type=int, default=2, help="recording frames between the views' sources")
    o.add_argument("--single-frame", action="store_true",
                   help="every view from the clip's first frame (any recording; the views share its noise)")
    o.add_argument("--fm", choices=["off", "fixed", "schedule", "learned"], default="off",
                   help="feature-metric factor")
    o.add_argument("--resolution", type=parse_resolution, default=None,
                   help="WxH of the clips (a multiple of 8); default: the checkpoint's training size")
    o.add_argument("--brightness", choices=BRIGHTNESS_MODES, default="auto",
                   help="auto scales each clip by one gain that brings its first view into the brightness band "
                        "the network was trained on, as a learned run does; off: as the source delivers them")
    o.add_argument("--raw-weights", action="store_true")
    o.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda[:k]")
    o.add_argument("--json", action="store_true")
    o.set_defaults(func=cmd_eval_rotation)

    x = sub.add_parser("export-onnx", help="export a checkpoint's encoders and update operator to ONNX")
    x.add_argument("--weights", type=weights_arg, default=SHIPPED,
                   help=f"checkpoint (.pt) or {SHIPPED} (default: the packaged weights)")
    x.add_argument("--out", required=True, help="folder for encoder.onnx and update.onnx")
    x.set_defaults(func=cmd_export_onnx)

    v = sub.add_parser("confidence", help="w^r / w^f maps per iteration and their mean against iteration")
    v.add_argument("dataset", help="dataset folder, or 'synthetic'")
    v.add_argument("--weights", type=weights_arg, default=SHIPPED, help=WEIGHTS_HELP.removeprefix("dvi: "))
    v.add_argument("--iters", type=int, default=15)
    v.add_argument("--clips", type=int, default=1, help="clips to average the curve over (maps: the first)")
    v.add_argument("--split", choices=["held-out", "validation"], default="held-out",
                   help="synthetic seeds: held-out (reported) or validation (for choosing checkpoints)")
    v.add_argument("--out", required=True, help="folder for maps.png, curve.png, summary.json")
    v.add_argument("--raw-weights", action="store_true",
                   help="run the checkpoint's raw weights, not its weight average (when it has one)")
    v.set_defaults(func=cmd_confidence)

    t = sub.add_parser("train", help="train the DVI network (stage 0 warm-up, 1, 2 or 3), resumable")
    t.add_argument("--stage", type=int, choices=[0, 1, 2, 3], required=True,
                   help="0: optional flow warm-up without the solver; 1-3: the paper's stages")
    t.add_argument("--config", default=None, help="YAML with net: and train: sections (configs/train_cpu.yaml)")
    t.add_argument("--out", required=True, help="run folder: last.pt, log.csv, loss.png (resumes if present)")
    t.add_argument("--steps", type=int, default=None, help="total steps of this stage")
    t.add_argument("--max-seconds", type=float, default=None, help="stop (checkpointed) after this long")
    t.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    t.add_argument("--init-from", default=None, help="checkpoint of the previous stage")
    t.add_argument("--trainable-from", default=None,
                   help="with --init-from: start this stage's trained modules from another checkpoint (e.g. a "
                        "stage-2 U-Net trained on another stage-1 network or resolution)")
    t.add_argument("--seed", type=int, default=None, help="first training world seed")
    t.add_argument("--metric-after", type=int, default=None, help="stage 2: step at which L_metric starts")
    t.add_argument("--lr", type=float, default=None, help="peak learning rate (the config's by default)")
    t.add_argument("--ema-decay", type=float, default=None,
                   help="decay of the weight average kept beside the raw weights (0: none; the config's by default)")
    t.add_argument("--state-noise", type=float, default=None,
                   help="stages 1-2: probability of a random kick to the solver state per iteration (0: off)")
    t.add_argument("--device", default=None, help="auto (CUDA when present, the default), cpu or cuda[:k]")
    t.add_argument("--data", default=None,
                   help="'synthetic' (default: our generator) or a dataset folder with ground-truth poses and "
                        "depth (TartanAir, TUM RGB-D, our ASL output), or a folder of such folders")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a train: option of the config, e.g. --set validate_every=250 --set "
                        "losses.target_flow=3 (repeatable; applied before the options above)")
    t.add_argument("--net-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a net: option of the config, e.g. --net-set imu_weight_min=1.0e-6 (repeatable); "
                        "the network shape must still fit --init-from's weights")
    t.add_argument("--no-plot", action="store_true")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=cmd_train)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return args.func(args)
    except DataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
