"""Learned DVI frontend process loop: frames in; factor packets out, each answered by a backend state.

The network iterations of a keyframe need the backend's estimate after the previous iteration, so the
frontend waits for the state whose sequence number matches the packet it sent (older states are stale and
dropped). If the backend dies or stops answering, the wait ends with a clear error instead of hanging.
"""

from __future__ import annotations

import logging
import time

from dvi_common.data.types import PinholeCamera
from dvi_common.pipeline.lifecycle import FINISHED, DownstreamFailure, Lifecycle, stage, upstream_messages
from dvi_common.transport.base import TOPIC_FACTORS, TOPIC_FRAMES, TOPIC_STATE

from .dvi_frontend import DviFrontend, DviFrontendConfig, DviFrontendSession

log = logging.getLogger(__name__)

PROCESS = "frontend"
UPSTREAM = "player"
DOWNSTREAM = "backend"
STATE_TIMEOUT_S = 120.0  # one backend solve; far above the seconds it takes


def await_state(states, life: Lifecycle, seq: int, timeout_s: float = STATE_TIMEOUT_S):
    """The backend's state answering packet ``seq`` from the ``states`` subscription; older states are stale
    and dropped. Raises DownstreamFailure if the backend dies or reports an error, or if no answer comes
    within ``timeout_s`` of the packet or of the backend's last status (its heartbeats during a long solve
    extend the wait)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        st = states.recv(timeout=life.poll_s)
        if st is None:
            life.check_downstream()
            t_end = max(t_end, life.heard.get(DOWNSTREAM, float("-inf")) + timeout_s)
            continue
        if st.header.seq == seq:
            return st
        log.debug("dropping a stale state (seq %d, waiting for %d)", st.header.seq, seq)
    raise DownstreamFailure(f"no state from the backend for packet {seq} within {timeout_s:.0f} s")


def run_dvi_frontend(transport, model, camera: PinholeCamera, config: DviFrontendConfig | None = None,
                     idle_timeout_s: float = 60.0, wait_subscribers_s: float = 60.0,
                     state_timeout_s: float = STATE_TIMEOUT_S, use_depth: bool = False,
                     right_camera: PinholeCamera | None = None) -> dict:
    """Process frames until the player has finished and every frame it sent is handled (``use_depth``:
    RGB-D, the frames' depth maps become inverse-depth measurements of the keyframes)."""
    fe = DviFrontend(model, camera, config, right_camera=right_camera)
    life = Lifecycle(transport, PROCESS, upstream=UPSTREAM, downstream=(DOWNSTREAM,), idle_timeout_s=idle_timeout_s)
    frames = transport.subscribe(TOPIC_FRAMES)
    states = transport.subscribe(TOPIC_STATE)
    if not transport.wait_for_subscribers(TOPIC_FACTORS, 1, timeout=wait_subscribers_s):
        raise TimeoutError(f"frontend: no subscriber on '{TOPIC_FACTORS}' after {wait_subscribers_s:.0f} s")

    def exchange(packet):
        seq = transport.publish(TOPIC_FACTORS, packet)
        return await_state(states, life, seq, state_timeout_s)

    session = DviFrontendSession(fe, exchange, heartbeat=life.heartbeat)
    done = keyframes = 0
    with stage(life, lambda: done, frames, states):
        for msg in upstream_messages(life, frames, lambda: done):
            image = msg.images.get(camera.name)
            if image is None:
                log.error("frame %d has no image from %s: skipped", msg.frame_index, camera.name)
            elif use_depth and msg.depth is None:
                log.error("frame %d has no depth map (RGB-D run): skipped", msg.frame_index)
            elif right_camera is not None and right_camera.name not in msg.images:
                log.error("frame %d has no image from %s (stereo run): skipped", msg.frame_index, right_camera.name)
            else:
                keyframes += session.add_frame(msg.frame_index, msg.header.stamp, image,
                                               msg.depth if use_depth else None,
                                               msg.images.get(right_camera.name) if right_camera else None)
            done += 1
            life.report_progress(done)
        life.report_progress(done, force=True)  # every frame handled: the player need not wait out the global phase
        session.finish()
        life.announce(FINISHED, session.sent)
        life.wait_drained(session.sent)
    log.info("frontend: %d frames, %d keyframes, %d packets%s", done, keyframes, session.sent,
             f", {fe.skipped_total} degraded frames passed over" if fe.skipped_total else "")
    return {"frames": done, "keyframes": keyframes, "packets": session.sent,
            "degraded_frames_set_aside": fe.skipped_total}
