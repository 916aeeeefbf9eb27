"""Classic frontend process loop: frames in, tracked features out."""

from __future__ import annotations

import logging

from dvi_common.data.types import Frame, PinholeCamera
from dvi_common.payloads import Header
from dvi_common.pipeline.lifecycle import FINISHED, Lifecycle, stage, upstream_messages
from dvi_common.transport.base import TOPIC_FEATURES, TOPIC_FRAMES

from .classic import ClassicFrontend, ClassicFrontendConfig

log = logging.getLogger(__name__)

PROCESS = "frontend"
UPSTREAM = "player"
DOWNSTREAM = "backend"


def run_classic_frontend(transport, cameras: list[PinholeCamera], config: ClassicFrontendConfig | None = None,
                         idle_timeout_s: float = 60.0, wait_subscribers_s: float = 60.0,
                         counts: dict | None = None) -> int:
    """Process frames until the player has finished and every frame it sent is handled.

    Returns the number of frames processed; ``counts``, when given, receives ``degraded_frames_set_aside``
    (frames the tracker dropped as unusable images). Raises RuntimeError if the player dies first or nothing
    arrives for ``idle_timeout_s``.
    """
    frontend = ClassicFrontend(cameras, config)
    # status first: once the player sees our data subscription, our status subscription already exists
    life = Lifecycle(transport, PROCESS, upstream=UPSTREAM, downstream=(DOWNSTREAM,), idle_timeout_s=idle_timeout_s)
    frames = transport.subscribe(TOPIC_FRAMES)
    if not transport.wait_for_subscribers(TOPIC_FEATURES, 1, timeout=wait_subscribers_s):
        raise TimeoutError(f"frontend: no subscriber on '{TOPIC_FEATURES}' after {wait_subscribers_s:.0f} s")
    done = sent = skipped = 0  # frames handled (for the player), feature packets sent (for the backend)
    with stage(life, lambda: sent, frames):
        for msg in upstream_messages(life, frames, lambda: done):
            frame = Frame(msg.frame_index, msg.header.stamp, msg.images, msg.depth)
            try:
                frontend.check_frame(frame)
            except ValueError as exc:  # an image the tracker cannot take: this frame is lost, the run goes on
                log.error("frame %d skipped: %s", msg.frame_index, exc)
                skipped += 1
            else:
                payload = frontend.process(frame, Header(TOPIC_FEATURES, 0, msg.header.stamp))
                life.wait_for_credit(sent)
                transport.publish(TOPIC_FEATURES, payload)
                sent += 1
            done += 1
            life.report_progress(done)
        life.report_progress(done, force=True)  # the player counts frames; FINISHED below counts packets
        life.announce(FINISHED, sent)
        life.wait_drained(sent)
    dropped = frontend.totals["dropped"]
    if counts is not None:
        counts["degraded_frames_set_aside"] = dropped
    log.info("frontend: processed %d frames%s%s", done, f" ({skipped} skipped)" if skipped else "",
             f", {dropped} dropped as unusable images (tracked over, carried on the IMU)" if dropped else "")
    return done
