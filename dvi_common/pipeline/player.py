"""Player: streams a :class:`Sequence` as timestamped camera frames and IMU batches.

Ordering contract (what the frontend and backend rely on): all IMU samples with ``t <= t_frame`` are
published before the frame at ``t_frame``; after the last frame a ``finished`` status follows. The player
keeps at most a window of frames ahead of its slowest consumer (see :mod:`.lifecycle`).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from ..data.sequence import Sequence
from ..errors import DataError
from ..payloads import CameraFramePayload, Header, ImuBatchPayload
from ..transport.base import TOPIC_FRAMES as FRAMES
from ..transport.base import TOPIC_IMU as IMU
from .lifecycle import ERROR, FINISHED, Lifecycle

log = logging.getLogger(__name__)

PROCESS = "player"
TRAILING_IMU_S = 0.1  # IMU streamed past the last frame, so the backend can propagate up to it


def imu_index_after(imu, t: float) -> int:
    """Index one past the last IMU sample with stamp <= t."""
    return int(np.searchsorted(imu.t, t, side="right"))


def frames_within_imu(seq: Sequence, n: int, warn: bool = True) -> int:
    """How many of the first ``n`` frames an inertial run can use: those up to the last IMU sample. Frames
    after the IMU's end (a recording whose IMU stopped first) would have no preintegration; they are left
    out with a warning instead of failing the run at the first of them."""
    if seq.imu is None or not len(seq.imu.t) or n == 0:
        return n
    usable = int(np.searchsorted(np.asarray(seq.frame_times[:n]), float(seq.imu.t[-1]), side="right"))
    if usable < n and warn:
        log.warning("the IMU ends at t=%.3f s: the last %d of %d frames come after it and are not used",
                    float(seq.imu.t[-1]), n - usable, n)
    return usable


def frames_to_run(seq: Sequence, max_frames: int | None, inertial: bool, warn: bool = True) -> int:
    """How many leading frames a run takes: ``max_frames`` of them at most, and for an inertial run none
    after the IMU's end (:func:`frames_within_imu`)."""
    n = len(seq) if max_frames is None else min(max_frames, len(seq))
    return frames_within_imu(seq, n, warn) if inertial else n


def play(seq: Sequence, transport, realtime: float = 0.0, max_frames: int | None = None,
         wait_subscribers_s: float = 30.0, expect: dict[str, int] | None = None,
         consumers: tuple[str, ...] = (), idle_timeout_s: float = 60.0, inertial: bool = False) -> int:
    """Publish the sequence; returns the number of frames sent.

    Args:
        realtime: playback speed (1.0 = recorded rate); 0 sends as fast as the consumers go.
        max_frames: stop after this many frames.
        expect: topic -> number of subscribers to wait for before streaming.
        consumers: processes whose progress reports pace the player (flow control) and which must
            acknowledge every frame before the player returns; empty: no pacing (in-process use).
        inertial: the run uses the IMU: frames after its last sample are not sent (:func:`frames_within_imu`).
    """
    expect = expect or {FRAMES: 1}
    life = Lifecycle(transport, PROCESS, downstream=consumers, idle_timeout_s=idle_timeout_s)
    for topic, n in expect.items():
        if not transport.wait_for_subscribers(topic, n, timeout=wait_subscribers_s):
            raise TimeoutError(f"player: no subscriber on '{topic}' after {wait_subscribers_s:.0f} s")
    imu = seq.imu
    k_imu = 0
    n = frames_to_run(seq, max_frames, inertial)
    t_wall0 = time.monotonic()
    t_seq0 = float(seq.frame_times[0]) if n else 0.0
    sent = 0

    def send_imu_until(t: float) -> None:
        nonlocal k_imu
        k_end = imu_index_after(imu, t)
        if k_end > k_imu:
            transport.publish(IMU, ImuBatchPayload(Header(IMU, 0, float(imu.t[k_end - 1])), imu.t[k_imu:k_end],
                                                   imu.gyro[k_imu:k_end], imu.accel[k_imu:k_end]))
            k_imu = k_end

    try:
        for i in range(n):
            t = float(seq.frame_times[i])
            if imu is not None:
                send_imu_until(t)
            try:
                frame = seq.frame(i)
            except DataError as exc:  # a corrupt image: report it, keep streaming the rest
                log.error("player: skipping frame %d: %s", i, exc)
                continue
            life.wait_for_credit(sent)
            if realtime > 0:
                delay = (t - t_seq0) / realtime - (time.monotonic() - t_wall0)
                if delay > 0:
                    time.sleep(delay)
            transport.publish(FRAMES, CameraFramePayload(Header(FRAMES, 0, t), i, frame.images, frame.depth))
            sent += 1
        if imu is not None and n:
            send_imu_until(float(seq.frame_times[n - 1]) + TRAILING_IMU_S)
        life.announce(FINISHED, sent)
        life.wait_drained(sent)
    except Exception as exc:
        life.announce(ERROR, sent, str(exc))
        raise
    finally:
        life.close()
    log.info("player: sent %d frames", sent)
    return sent
