"""Entry points of the three processes: ``dvi-player``, ``dvi-frontend``, ``dvi-backend``.

Each opens the dataset itself (for calibration; only the player reads images), connects to its peers
over zenoh (peer mode, loopback by default, multicast scouting off), runs its loop, and on exit writes
``<out>/process_<name>.json`` with its peak resident memory, so the orchestrator can report it.
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import signal
import sys
import time
from pathlib import Path

from dvi_common.errors import DataError

from .learned_options import add_learned_run_options
from .resolution import parse_resolution_or_native

SENSORS = ("stereo-imu", "mono-imu", "stereo", "mono", "rgbd", "rgbd-imu")
CLASSIC_SENSORS = ("stereo-imu", "mono-imu")
DVI_SENSORS = SENSORS
SYSTEMS = ("classic", "dvi")
DEFAULT_RESOLUTION = (376, 240)  # the classic frontend's pixel thresholds are tuned for this size
PROCESS_REPORT = "process_{}.json"
# zenoh's own warnings (a transport closed, a message it could not send) reach stderr; RUST_LOG overrides. The
# orchestrator's "scouting delay elapsed" at start-up (peers not listening yet, retried) is left out.
ZENOH_LOG_LEVEL = "warn,zenoh::net::runtime::orchestrator=error"


def common_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog)
    p.add_argument("dataset", help="dataset folder (EuRoC ASL, TartanAir, TUM RGB-D)")
    p.add_argument("--sensors", choices=SENSORS, default="stereo-imu")
    p.add_argument("--resolution", type=parse_resolution_or_native, default=DEFAULT_RESOLUTION,
                   help="WxH images are resized to (or 'native')")
    p.add_argument("--namespace", default="default", help="zenoh key prefix of this run")
    p.add_argument("--listen", action="append", default=None,
                   help="zenoh endpoint to listen on (default tcp/127.0.0.1:<port>); repeatable")
    p.add_argument("--connect", action="append", default=[], help="zenoh endpoint of a peer; repeatable")
    p.add_argument("--zenoh-config", default=None, help="zenoh JSON5 config (TLS, auth, wider endpoints)")
    p.add_argument("--out", default=None, help="folder for outputs and the process report")
    p.add_argument("--idle-timeout", type=float, default=60.0, help="s without input before giving up")
    p.add_argument("--die-with-parent", action="store_true", help="exit when the starting process dies")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _check_sensors(args, supported: tuple[str, ...]) -> None:
    if args.sensors not in supported:
        raise DataError(f"the {args.system} system supports --sensors {', '.join(supported)} (got {args.sensors})")


def _open(args):
    from dvi_common.data.open import open_sequence

    return open_sequence(args.dataset, stereo=args.sensors.startswith("stereo"), resolution=args.resolution)


def _transport(args, process: str):
    from dvi_common.transport import ZenohConfig, ZenohTransport

    return ZenohTransport(ZenohConfig(process=process, namespace=args.namespace, listen=args.listen,
                                      connect=args.connect, config_file=args.zenoh_config))


def _report(args, process: str, extra: dict, t0: float) -> None:
    if not args.out:
        return
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    (out / PROCESS_REPORT.format(process)).write_text(json.dumps(
        {"process": process, "peak_rss_mb": round(peak_kb / 1024.0, 1), "wall_s": round(time.time() - t0, 3),
         **extra}))


def _die_with_parent() -> None:
    """Ask the kernel to SIGTERM this process when its parent dies (Linux), so no orphan keeps running."""
    try:
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def _init_zenoh_log() -> None:
    """Route zenoh's Rust log to stderr at ZENOH_LOG_LEVEL (or RUST_LOG), so transport trouble is seen."""
    import zenoh

    zenoh.init_log_from_env_or(ZENOH_LOG_LEVEL)


def _main(process: str, argv, build, run) -> int:
    p = common_parser(f"dvi-{process}")
    build(p)
    args = p.parse_args(argv)
    if args.die_with_parent:
        _die_with_parent()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # run finally blocks: sessions close cleanly
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format=f"%(asctime)s {process} %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    _init_zenoh_log()
    t0 = time.time()
    try:
        seq = _open(args)
        with _transport(args, process) as transport:
            extra = run(args, seq, transport) or {}
    except DataError as exc:
        print(f"{process}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # any failure ends the process with a clear message and a non-zero code
        logging.getLogger(process).error("%s: %s", type(exc).__name__, exc,
                                         exc_info=args.verbose or not isinstance(exc, RuntimeError))
        return 1
    _report(args, process, extra, t0)
    return 0


def main_player(argv=None) -> int:
    def build(p):
        p.add_argument("--realtime", type=float, default=0.0, help="playback speed, 0 = as fast as consumed")
        p.add_argument("--max-frames", type=int, default=None)
        p.add_argument("--system", choices=SYSTEMS, default="classic",
                       help="who paces the player: classic backends count frames, the dvi backend packets")

    def run(args, seq, transport):
        from dvi_common.pipeline.player import play

        imu_topic_subs = 1 if seq.imu is not None else 0
        expect = {"frames": 1, **({"imu": imu_topic_subs} if imu_topic_subs else {})}
        # the classic backend acknowledges one feature packet per frame; the dvi backend answers the
        # frontend's packets (a few per keyframe), so only the frontend paces the player there
        consumers = ("frontend", "backend") if imu_topic_subs and args.system == "classic" else ("frontend",)
        return {"frames": play(seq, transport, realtime=args.realtime, max_frames=args.max_frames, expect=expect,
                               consumers=consumers, idle_timeout_s=args.idle_timeout,
                               inertial=args.sensors.endswith("imu"))}

    return _main("player", argv, build, run)


def add_frontend_options(p: argparse.ArgumentParser) -> None:
    """The ``dvi-frontend`` process's own options on top of :func:`common_parser`'s."""
    p.add_argument("--system", choices=SYSTEMS, default="classic")
    add_learned_run_options(p)


def main_frontend(argv=None) -> int:
    def run(args, seq, transport):
        if args.system == "dvi":
            from frontend.dvi_node import run_dvi_frontend

            from .dvi_run import frontend_config, load_network

            _check_sensors(args, DVI_SENSORS)
            model, train_cfg = load_network(args.weights, args.onnx, args.precision)
            fcfg = frontend_config(args.iterations, args.global_iterations, args.keyframe_flow, args.brightness,
                                   train_cfg)
            right = seq.cameras[1] if args.sensors.startswith("stereo") else None
            return run_dvi_frontend(transport, model, seq.camera, fcfg, idle_timeout_s=args.idle_timeout,
                                    use_depth=args.sensors.startswith("rgbd"), right_camera=right)
        _check_sensors(args, CLASSIC_SENSORS)
        from frontend.classic_node import run_classic_frontend

        cams = seq.cameras[:2] if args.sensors == "stereo-imu" else seq.cameras[:1]
        counts: dict = {}
        frames = run_classic_frontend(transport, cams, idle_timeout_s=args.idle_timeout, counts=counts)
        return {"frames": frames, **counts}

    return _main("frontend", argv, add_frontend_options, run)


def main_backend(argv=None) -> int:
    def build(p):
        p.add_argument("--system", choices=SYSTEMS, default="classic")
        p.add_argument("--solver", choices=["isam2", "lm"], default="isam2")
        p.add_argument("--window", type=int, default=10, help="keyframes in the sliding window")
        p.add_argument("--no-zero-motion", dest="zero_motion", action="store_false",
                       help="no zero-motion updates while the body stands still")

    def run(args, seq, transport):
        inertial = args.sensors.endswith("imu")
        if inertial and (seq.imu is None or seq.imu_noise is None):
            raise DataError(f"the {args.system} VIO backend needs IMU data and its noise parameters", args.dataset)
        if not args.out:
            raise DataError("dvi-backend needs --out for the trajectory")
        if args.system == "dvi":
            from backend.dense_node import run_dvi_backend

            from .dvi_run import backend_config, imu_rate_hz

            _check_sensors(args, DVI_SENSORS)
            noise = seq.imu_noise if inertial else None
            rate = imu_rate_hz(seq) if inertial else None
            right = seq.cameras[1] if args.sensors.startswith("stereo") else None
            return run_dvi_backend(transport, seq.camera, noise, rate, args.out,
                                   backend_config(args.window, args.zero_motion),
                                   idle_timeout_s=args.idle_timeout, right_camera=right, solver=args.solver)
        _check_sensors(args, CLASSIC_SENSORS)
        from backend.classic_node import run_classic_backend

        from .run import classic_config

        cams = seq.cameras[:2] if args.sensors == "stereo-imu" else seq.cameras[:1]
        return run_classic_backend(transport, cams, seq.imu_noise, args.out, solver=args.solver,
                                   sensors=args.sensors, window=args.window, idle_timeout_s=args.idle_timeout,
                                   config=classic_config(args.zero_motion))

    return _main("backend", argv, build, run)


if __name__ == "__main__":
    role = sys.argv[1]
    sys.exit({"player": main_player, "frontend": main_frontend, "backend": main_backend}[role](sys.argv[2:]))
