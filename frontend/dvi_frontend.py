"""Learned DVI frontend: keyframe selection, the keyframe graph and one network iteration per backend state.

State (DROID-SLAM's "video"): per keyframe its frame index, time and encoder outputs; per edge (i, j) the
GRU hidden state. The estimate (poses, inverse depths) is owned by the backend and arrives as a
:class:`StatePayload`; each :meth:`DviFrontend.iterate` looks up correlation at the projections that
estimate induces, runs the multi-head update and returns a :class:`DenseFactorPacketPayload`.

Keyframes: a frame becomes one when the network's flow to the last keyframe (one update at zero motion,
DROID's motion filter) averages more than ``keyframe_flow`` grid pixels. A frame much darker, brighter or
blurrier than the last frame taken (:class:`dvi_common.image_quality.DegradedFrameGate`) is passed over, at
most ``max_skipped_frames`` in a row: its flow would be guessed, and as a keyframe it would feed every edge
into it. A new keyframe gets edges in both directions to the ``radius`` previous ones; edges to keyframes
outside the backend's window (or to sources it froze) are dropped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from dvi_common.data.types import PinholeCamera
from dvi_common.image_quality import MAX_PASSED_OVER, DegradedFrameGate, image_quality
from dvi_common.payloads import DenseFactorPacketPayload, Header, StatePayload, split_edges
from dvi_common.transport.codec import DEFAULT_MAX_MESSAGE_BYTES

from . import lie_torch as lie
from .brightness import apply_gain, brightness_gain
from .clip_solver import DISP_INIT, grid_intrinsics, grid_inverse_depth, motion_input
from .net.corr import CorrPyramid
from .net.model import ENCODER_STRIDE
from .projective import coords_grid, projective_transform

log = logging.getLogger(__name__)

KEYFRAME_FLOW_GRID_PX = 1.0
"""Mean flow (grid pixels) to the last keyframe that makes a new keyframe: about the low end of the
training clips' spacing (1-4 grid pixels between frames)."""
MOTION_ITERATIONS = 3  # flow-only updates (no geometry) the motion filter runs on (last keyframe, frame)
SPATIAL_MAX_FLOW_GRID_PX = 4.0  # global graph: keyframes this close in induced flow get a spatial edge
EDGE_CHUNK = 64
"""Edges per update-operator pass. Each edge's all-pairs correlation volume is (h*w)^2 floats, 3.7 MB at
320x192, so the global phase's graph in one pass held gigabytes (12.8 GB peak over the 1488 edges of the
replayed MH_03 flight's first 60 s); the sliding window's graph fits in one chunk."""
CORR_CACHE_BYTES = 512 * 2**20
"""Correlation pyramids kept per edge graph (the window's, the global phase's): an edge's features never
change, so its pyramid is built once, not once per iteration (the build was a quarter of a learned run's
time). At 320x192 an edge's pyramid is 4.8 MB, so the window's graph (tens of edges) fits; past the budget
(a long flight's global graph) the remaining edges' pyramids are rebuilt each iteration as before."""
MAX_KEYFRAME_GAP_S = 0.5  # a keyframe at least this often: IMU preintegration weakens over long gaps
GLOBAL_PART_BYTES = DEFAULT_MAX_MESSAGE_BYTES // 4
"""Edge arrays per message of a global iteration (about 15 KB an edge at 320x192): a long flight's graph
exceeds the transport's message limit in one packet, so it goes in parts well under the limit."""


@dataclass
class DviFrontendConfig:
    """Keyframe graph settings.

    Attributes:
        keyframe_flow: motion-filter threshold (grid pixels); radius: edges to this many previous keyframes.
        max_skipped_frames: degraded frames passed over in a row at most (0: none); the next is taken as it is
            (a real change of light, not a bad image).
        iterations: network + backend iterations per new keyframe; feature_metric: send w^f and F^a.
        global_iterations: iterations of the global (VI-SLAM) phase at the end of the run (0: VIO only);
        spatial_max_flow, spatial_per_keyframe: spatial edges of the global frame graph.
        brightness_band: (low, high) mean brightness the network was trained on: the first frame fixes one
            gain for the run that brings it into the band (:mod:`frontend.brightness`), fixed again when the
            degraded-frame gate confirms a lasting change of light (a badly exposed first frame among them);
            None: images as delivered.
    """

    keyframe_flow: float = KEYFRAME_FLOW_GRID_PX
    max_keyframe_gap_s: float = MAX_KEYFRAME_GAP_S
    radius: int = 2
    max_skipped_frames: int = MAX_PASSED_OVER
    iterations: int = 4
    feature_metric: bool = True
    global_iterations: int = 0
    spatial_max_flow: float = SPATIAL_MAX_FLOW_GRID_PX
    spatial_per_keyframe: int = 2
    brightness_band: tuple[float, float] | None = None


@dataclass
class _Keyframe:
    frame: int
    t: float
    fmap: torch.Tensor  # (fdim,h,w)
    net0: torch.Tensor  # (hidden,h,w)
    inp: torch.Tensor  # (cdim,h,w)
    app: torch.Tensor | None  # (adim,H,W)
    sent_app: bool = False
    right_fmap: torch.Tensor | None = None  # (fdim,h,w) of the right image (stereo)


@dataclass
class _EdgeState:
    """What an edge carries between iterations: the GRU state (hidden,h,w), its last targets (h,w,2), None
    before its first iteration, and its correlation pyramid once built (while the graph's budget allows)."""

    net: torch.Tensor
    target: torch.Tensor | None = None
    corr: CorrPyramid | None = None


class DviFrontend:
    """Keyframes, edges and network iterations for one monocular camera at the network's resolution.

    Args:
        model: :class:`frontend.net.model.DVINet` (eval mode) or :class:`frontend.onnx_runtime.OnnxDVINet`.
        camera: the camera at the resolution of the images passed in (multiples of 8).
    """

    def __init__(self, model, camera: PinholeCamera, config: DviFrontendConfig | None = None,
                 right_camera: PinholeCamera | None = None):
        self.model = model
        self.cfg = config or DviFrontendConfig()
        self.camera = camera
        self.right_camera = right_camera
        if right_camera is not None and not np.allclose(right_camera.K, camera.K, rtol=1e-6):
            raise ValueError("stereo needs rectified cameras with one K (the EuRoC reader rectifies)")
        self.T_bc1 = None if right_camera is None else torch.as_tensor(right_camera.T_bc, dtype=torch.float32)
        if camera.width % ENCODER_STRIDE or camera.height % ENCODER_STRIDE:
            raise ValueError(f"image size {camera.width}x{camera.height} must be a multiple of {ENCODER_STRIDE}")
        K = camera.K
        self.intr = grid_intrinsics(torch.tensor([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dtype=torch.float32))
        self.h, self.w = camera.height // ENCODER_STRIDE, camera.width // ENCODER_STRIDE
        self.T_bc = torch.as_tensor(camera.T_bc, dtype=torch.float32)
        self.keyframes: list[_Keyframe] = []
        self.hidden: dict[tuple[int, int], _EdgeState] = {}  # (frame i, frame j) -> GRU state, last targets
        self.archive: dict[int, _Keyframe] = {}  # every keyframe, with a global phase (no appearance kept)
        self.global_hidden: dict[tuple[int, int], _EdgeState] = {}
        self.keyframe_flow: float | None = None  # the newest keyframe's motion-filter flow from the previous one
        self.gain: float | None = None  # brightness gain: the first frame's, or a lasting new light's
        self.gate = DegradedFrameGate(self.cfg.max_skipped_frames)  # ValueError below 0

    @property
    def skipped_total(self) -> int:
        """Degraded frames passed over so far."""
        return self.gate.total

    # ------------------------------------------------------------------------------------ keyframes
    def check_images(self, frame: int, image: np.ndarray | None, right_image: np.ndarray | None = None,
                     depth: np.ndarray | None = None) -> list[np.ndarray]:
        """The frame's images as the network takes them (left, then right for stereo); ValueError for a missing
        image, one of another size than the camera's (H,W), one not 8-bit grey, or a depth map (H,W) of
        another size."""
        images = [image] if self.right_camera is None else [image, right_image]
        for im in images:
            if im is None or np.shape(im) != (self.camera.height, self.camera.width):
                raise ValueError(f"frame {frame}: image {None if im is None else np.shape(im)} does not match the "
                                 f"camera {self.camera.height}x{self.camera.width}")
            if getattr(im, "dtype", None) != np.uint8:  # scaled by 1/255 below: another would be silently wrong
                raise ValueError(f"frame {frame}: images must be 8-bit grey (uint8) arrays, got "
                                 f"{getattr(im, 'dtype', type(im).__name__)}")
        if depth is not None and np.shape(depth) != (self.camera.height, self.camera.width):
            raise ValueError(f"frame {frame}: depth map {np.shape(depth)} does not match the camera "
                             f"{self.camera.height}x{self.camera.width}")
        return images

    @torch.no_grad()
    def add_frame(self, frame: int, t: float, image: np.ndarray, right_image: np.ndarray | None = None) -> bool:
        """Encode a grey uint8 image (H,W) (and the right one of a stereo rig); keep it as a keyframe when it
        moved enough. Returns True if kept."""
        images = self.check_images(frame, image, right_image)
        quality = image_quality(images[0])
        if self.gate.pass_over(quality):
            self.keyframe_flow = None
            ref = self.gate.reference
            log.info("frame %d passed over: a degraded image (mean grey %.0f, sharpness %.1f against %.0f, %.1f)",
                     frame, quality.mean_grey, quality.sharpness, ref.mean_grey, ref.sharpness)
            return False
        x = np.stack([np.ascontiguousarray(im, dtype=np.float32) / 255.0 for im in images])
        if self.cfg.brightness_band is not None:
            if self.gain is None or self.gate.light_changed:  # the light the gain was fixed by has gone
                changed = self.gain is not None
                self.gain = brightness_gain(float(x[0].mean()), self.cfg.brightness_band)
                if self.gain != 1.0 or changed:
                    log.info("frame %d: brightness %.3f%s, trained band %.2f-%.2f: images scaled by %.3f", frame,
                             float(x[0].mean()), " after a lasting change of light" if changed else "",
                             *self.cfg.brightness_band, self.gain)
            x = apply_gain(x, self.gain)
        x = torch.from_numpy(x)[:, None]
        enc = self.model.encode(x, appearance=self.cfg.feature_metric)
        kf = _Keyframe(frame, float(t), enc.fmap[0], enc.net0[0], enc.inp[0],
                       None if enc.app is None else enc.app[0], right_fmap=enc.fmap[1] if len(images) > 1 else None)
        self.keyframe_flow = None
        if self.keyframes:
            last = self.keyframes[-1]
            flow = self._motion(last, kf)  # also for a keyframe made by the time gap: the backend's zero-motion test
            if kf.t - last.t < self.cfg.max_keyframe_gap_s and flow < self.cfg.keyframe_flow:
                return False
            self.keyframe_flow = flow if np.isfinite(flow) else None  # not measured: never "still"
        self.keyframes.append(kf)
        if self.cfg.global_iterations > 0:  # only the global phase reads keyframes that left the window
            self.archive[kf.frame] = kf
        n = len(self.keyframes)
        for prev in self.keyframes[max(0, n - 1 - self.cfg.radius):n - 1]:
            for a, b in ((prev, kf), (kf, prev)):
                self.hidden[(a.frame, b.frame)] = _EdgeState(a.net0.clone())
        if kf.right_fmap is not None:  # the stereo edge: (i, i) is left i -> right i
            self.hidden[(kf.frame, kf.frame)] = _EdgeState(kf.net0.clone())
        return True

    def _motion(self, last: _Keyframe, new: _Keyframe) -> float:
        """Mean flow (grid pixels) from ``last`` to ``new`` after a few flow-only network updates from zero
        motion (DROID's motion filter, iterated like RAFT so a partly trained network still converges)."""
        cfg = self.model.cfg
        corr_fn = CorrPyramid(last.fmap[None], new.fmap[None], cfg.corr_levels, cfg.corr_radius)
        coords0 = coords_grid(self.h, self.w, last.fmap.dtype)[None]
        coords1 = coords0.clone()
        net = last.net0[None]
        for _ in range(MOTION_ITERATIONS):  # each update starts at the previous targets: zero residual
            net, delta, _, _, _ = self.model.update(net, last.inp[None], corr_fn(coords1),
                                                    motion_input(coords0, coords1))
            coords1 = coords1 + delta.permute(0, 2, 3, 1)
        return float((coords1 - coords0).norm(dim=-1).mean())

    def forget(self, window_frames: list[int], frozen: list[int] = ()) -> None:
        """Drop keyframes the backend no longer holds and edges it no longer uses."""
        keep = set(int(f) for f in window_frames)
        frozen = set(int(f) for f in frozen)
        for k in self.keyframes:
            if k.frame not in keep:
                k.app = None  # the global phase runs without the feature-metric factor: free the memory
        self.keyframes = [k for k in self.keyframes if k.frame in keep]
        self.hidden = {e: h for e, h in self.hidden.items() if e[0] in keep and e[1] in keep and e[0] not in frozen}

    # ------------------------------------------------------------------------------------ iterations
    @torch.no_grad()
    def iterate(self, state: StatePayload, iteration: int = 0) -> DenseFactorPacketPayload | None:
        """One network iteration at the backend's window estimate; None when there is no edge to update."""
        self.forget(list(state.frame_indices))
        index = {int(f) for f in state.frame_indices}
        edges = [e for e in self.hidden if e[0] in index and e[1] in index]
        if not edges:
            return None
        return self._run_edges(state, edges, self.hidden, {k.frame: k for k in self.keyframes}, iteration,
                               feature_metric=self.cfg.feature_metric, global_phase=False)

    @torch.no_grad()
    def iterate_global(self, state: StatePayload, edges: list[tuple[int, int]],
                       iteration: int = 0, on_chunk=None) -> DenseFactorPacketPayload | None:
        """One network iteration over ``edges`` (frame pairs) of every keyframe at the global estimate; the
        GRU states of these edges persist across global iterations (fresh from the source's context).
        ``on_chunk()`` is called after each chunk of edges (a long flight's pass takes minutes)."""
        if not edges:
            return None
        for e in edges:
            if e not in self.global_hidden:
                self.global_hidden[e] = _EdgeState(self.archive[e[0]].net0.clone())
        return self._run_edges(state, edges, self.global_hidden, self.archive, iteration, feature_metric=False,
                               global_phase=True, on_chunk=on_chunk)

    def _run_edges(self, state, edges, hidden, by_frame, iteration, feature_metric, global_phase, on_chunk=None):
        index = {int(f): k for k, f in enumerate(state.frame_indices)}
        K = len(index)
        stereo = [a == b for a, b in edges]  # (i, i): left i -> right i
        ii = torch.tensor([index[a] for a, _ in edges])
        jj = torch.tensor([index[b] + (K if s else 0) for (_, b), s in zip(edges, stereo)])
        G, disps = self._geometry(state)
        if any(stereo):  # right-camera poses after the left ones; only the left images own depth
            T_wc1 = torch.as_tensor(state.T_wb, dtype=torch.float32) @ self.T_bc1
            G = torch.cat([G, lie.inv(T_wc1)])
            disps = torch.cat([disps, torch.ones_like(disps)])
        coords1, _ = projective_transform(G, disps, self.intr, ii, jj)
        coords0 = coords_grid(self.h, self.w, coords1.dtype)
        outs = []
        for k in range(0, len(edges), EDGE_CHUNK):
            outs.append(self._update_chunk(edges[k:k + EDGE_CHUNK], stereo[k:k + EDGE_CHUNK],
                                           coords1[k:k + EDGE_CHUNK], coords0, hidden, by_frame))
            if on_chunk is not None:
                on_chunk()
        target, w_r, w_f, w_u = (torch.cat(parts) for parts in zip(*outs))
        appearance = {}
        if feature_metric:
            for k in self.keyframes:
                if k.app is not None and not k.sent_app:
                    appearance[k.frame] = k.app.numpy().astype(np.float32)
                    k.sent_app = True
        frames = np.array([a for a, _ in edges], np.int64), np.array([b for _, b in edges], np.int64)
        return DenseFactorPacketPayload(
            Header("factors", iteration, float(state.times[-1]) if len(state.times) else 0.0), iteration,
            frames[0], frames[1], target.numpy().astype(np.float32),
            w_r.permute(0, 2, 3, 1).numpy().astype(np.float32),
            w_f[:, 0].numpy().astype(np.float32) if feature_metric else None, appearance,
            None if global_phase else w_u.numpy().astype(np.float32), global_phase=global_phase,
            jj_camera=np.array(stereo, np.int64) if any(stereo) else None)

    def _update_chunk(self, edges, stereo, coords1, coords0, hidden, by_frame):
        """One update-operator pass over ``edges`` (at most :data:`EDGE_CHUNK`), their GRU states and targets
        stored in ``hidden``; returns (targets (E,h,w,2), w_r (E,2,h,w), w_f (E,1,h,w), w_u (E,))."""
        corr = CorrPyramid.join(self._edge_pyramids(edges, stereo, hidden, by_frame))(coords1)
        # the residual input: each edge's previous targets against the correspondences induced by the
        # backend's new estimate (zero for an edge's first iteration)
        prev = torch.stack([hidden[e].target if hidden[e].target is not None else coords1[k]
                            for k, e in enumerate(edges)])
        net = torch.stack([hidden[e].net for e in edges])
        inp = torch.stack([by_frame[a].inp for a, _ in edges])
        net, delta, w_r, w_f, w_u = self.model.update(net, inp, corr, motion_input(coords0, coords1, prev))
        target = coords1 + delta.permute(0, 2, 3, 1)
        for k, e in enumerate(edges):
            hidden[e] = _EdgeState(net[k], target[k], hidden[e].corr)
        return target, w_r, w_f, w_u

    @staticmethod
    def release_pyramids(hidden: dict) -> None:
        """Drop the correlation pyramids the edges of ``hidden`` keep (rebuilt if an edge iterates again)."""
        for st in hidden.values():
            st.corr = None

    def _edge_pyramids(self, edges, stereo, hidden, by_frame) -> list[CorrPyramid]:
        """Each edge's correlation pyramid: the one its state keeps, else built (all missing ones in one
        batch) and kept while the graph's pyramids stay under :data:`CORR_CACHE_BYTES`."""
        cfg = self.model.cfg
        have = {e: hidden[e].corr for e in edges if hidden[e].corr is not None}
        missing = [k for k, e in enumerate(edges) if e not in have]
        if missing:
            f1 = torch.stack([by_frame[edges[k][0]].fmap for k in missing])
            f2 = torch.stack([by_frame[edges[k][1]].right_fmap if stereo[k] else by_frame[edges[k][1]].fmap
                              for k in missing])
            built = CorrPyramid(f1, f2, cfg.corr_levels, cfg.corr_radius)
            held = sum(st.corr.nbytes for st in hidden.values() if st.corr is not None)
            room = max(0, CORR_CACHE_BYTES - held) // max(1, built.nbytes // len(missing))
            for n, k in enumerate(missing):
                one = built.edge(n)
                have[edges[k]] = one
                if n < room:  # a kept view would hold the whole batch alive after its other edges go
                    hidden[edges[k]].corr = one if len(missing) == 1 else one.copy()
        return [have[e] for e in edges]

    def _geometry(self, state: StatePayload) -> tuple[torch.Tensor, torch.Tensor]:
        """Camera-from-world poses (K,4,4) and inverse depths (K,h,w) of a state's keyframes."""
        T_wc = torch.as_tensor(state.T_wb, dtype=torch.float32) @ self.T_bc
        disps = torch.stack([torch.as_tensor(state.depths[int(f)], dtype=torch.float32) for f in state.frame_indices])
        return lie.inv(T_wc), disps

    def global_edges(self, state: StatePayload, on_source=None) -> list[tuple[int, int]]:
        """The global frame graph over a state's keyframes: temporal edges (both directions, ``radius``) plus
        spatial ones: for each keyframe, up to ``spatial_per_keyframe`` non-adjacent keyframes whose mean
        induced flow from it (the current poses and depths) is below ``spatial_max_flow`` grid pixels with at
        least half of its points in view (DROID's flow distance: scale-free, it needs no metric threshold).
        ``on_source()`` is called after each source keyframe's search (n^2 projections on a long flight)."""
        frames = [int(f) for f in state.frame_indices if int(f) in self.archive]
        r = self.cfg.radius
        edges = {(a, b) for i, a in enumerate(frames) for b in frames[max(0, i - r):i + r + 1] if a != b}
        edges |= {(a, a) for a in frames if self.archive[a].right_fmap is not None}  # stereo edges
        n = len(frames)
        if n <= r + 1:
            return sorted(edges)
        G, disps = self._geometry(state)
        pos = {int(f): k for k, f in enumerate(state.frame_indices)}
        grid = coords_grid(self.h, self.w, G.dtype)
        # one source keyframe at a time: all pairs at once held n^2 projected grids (gigabytes for a long flight)
        for i, a in enumerate(frames):
            targets = [b for k, b in enumerate(frames) if abs(k - i) > r]
            if not targets:
                continue
            jj = torch.tensor([pos[b] for b in targets])
            ii = torch.full_like(jj, pos[a])
            coords, valid = projective_transform(G, disps, self.intr, ii, jj)
            inside = valid * ((coords[..., 0] >= 0) & (coords[..., 0] <= self.w - 1) & (coords[..., 1] >= 0)
                              & (coords[..., 1] <= self.h - 1)).to(valid.dtype)
            flow = (coords - grid).norm(dim=-1)
            frac = inside.mean((1, 2))
            dist = (flow * inside).sum((1, 2)) / inside.sum((1, 2)).clamp_min(1.0)
            close = [(d, b) for b, d, fr in zip(targets, dist.tolist(), frac.tolist())
                     if fr >= 0.5 and d < self.cfg.spatial_max_flow]
            for _, b in sorted(close)[:self.cfg.spatial_per_keyframe]:
                edges.add((a, b))
                edges.add((b, a))
            if on_source is not None:
                on_source()
        return sorted(edges)

    def initial_depth(self) -> np.ndarray:
        """(h,w) starting inverse depth of a new keyframe (the clip solver's constant, as in training)."""
        return np.full((self.h, self.w), DISP_INIT)


class DviFrontendSession:
    """Frames in, factor packets out, one backend state back per packet (request / response).

    The loop both the sequential runner and the frontend process drive; ``exchange(packet)`` delivers a
    packet to the backend and returns its answer. A new keyframe costs ``1 + iterations`` exchanges: one that
    opens it (no edges; it carries the times of the non-keyframes since the previous packet), then one per
    network iteration.
    """

    def __init__(self, frontend: DviFrontend, exchange, heartbeat=None):
        """``heartbeat()``, if given, is called after each keyframe iteration and during the global phase's
        long network passes (a process tells its peers it is working)."""
        self.fe = frontend
        self.exchange = exchange
        self.heartbeat = heartbeat
        self.pending: list[float] = []
        self.state: StatePayload | None = None
        self.sent = 0
        self.t_last = -np.inf  # time of the last frame taken
        self.skipped = 0  # frames refused for their time stamp or their images

    def add_frame(self, frame: int, t: float, image: np.ndarray, depth: np.ndarray | None = None,
                  right_image: np.ndarray | None = None) -> bool:
        """Process one frame (``depth``: (H,W) metres from an RGB-D sensor; ``right_image``: the stereo rig's
        right image); True if it became a keyframe. A frame whose time is not finite or not after the last
        frame's is skipped (logged): the backend's keyframes and pose times must increase. So is a frame whose
        images or depth map the network cannot take (size, type: :meth:`DviFrontend.check_images`)."""
        if not (np.isfinite(t) and t > self.t_last):
            log.error("frame %d skipped: its time %r is not after the last frame's (%r)", frame, t, self.t_last)
            self.skipped += 1
            return False
        try:
            self.fe.check_images(frame, image, right_image, depth)
        except ValueError as exc:
            log.error("frame %d skipped: %s", frame, exc)
            self.skipped += 1
            return False
        self.t_last = float(t)
        if not self.fe.add_frame(frame, t, image, right_image):
            self.pending.append(float(t))
            return False
        observed = None
        if depth is not None:  # the same cell averaging as training's depth supervision
            observed = grid_inverse_depth(torch.as_tensor(np.asarray(depth, np.float64))[None])[0].numpy()
        self.state = self._send(self._control_packet(t, new_keyframe=frame, observed=observed))
        for it in range(self.fe.cfg.iterations):
            packet = self.fe.iterate(self.state, it)
            if packet is None:
                break
            self.state = self._send(packet, t)
            if self.heartbeat is not None:
                self.heartbeat()  # a keyframe's iterations take seconds on a CPU, between progress reports
        self.fe.forget(list(self.state.frame_indices))
        return True

    def finish(self) -> None:
        """Ask for the poses of the trailing non-keyframes (and the last keyframe's final estimate), then run
        the global phase if configured."""
        self._send(self._control_packet(self.pending[-1] if self.pending else 0.0))
        if self.fe.cfg.global_iterations <= 0 or not self.fe.archive:
            return
        start = self._control_packet(0.0)
        start.global_phase = True
        state = self._send(start)  # the backend answers with every keyframe
        self.fe.release_pyramids(self.fe.hidden)  # the window is done: its budget goes to the global graph
        edges = self.fe.global_edges(state, on_source=self.heartbeat)
        log.info("global phase: %d keyframes, %d edges, %d iterations", len(state.frame_indices), len(edges),
                 self.fe.cfg.global_iterations)
        for it in range(self.fe.cfg.global_iterations):
            packet = self.fe.iterate_global(state, edges, it, on_chunk=self.heartbeat)
            if packet is None:
                break
            *parts, last = split_edges(packet, GLOBAL_PART_BYTES)
            for part in parts:
                self._send(part)  # answered with an empty state: the backend solves at the last part
            state = self._send(last)
        self.fe.release_pyramids(self.fe.global_hidden)

    def _initial_depth(self) -> np.ndarray:
        """A new keyframe starts at the median inverse depth of the newest keyframe (constant at the start)."""
        if self.state is None or not len(self.state.frame_indices):
            return self.fe.initial_depth()
        last = self.state.depths[int(self.state.frame_indices[-1])]
        return np.full(last.shape, float(np.median(last)))

    def _control_packet(self, t: float, new_keyframe: int | None = None,
                        observed: np.ndarray | None = None) -> DenseFactorPacketPayload:
        h, w = self.fe.h, self.fe.w
        pkt = DenseFactorPacketPayload(Header("factors", 0, float(t)), 0, np.zeros(0, np.int64), np.zeros(0, np.int64),
                                       np.zeros((0, h, w, 2), np.float32), np.zeros((0, h, w, 2), np.float32),
                                       pose_times=np.asarray(self.pending, np.float64))
        if new_keyframe is not None:
            pkt.new_keyframe, pkt.new_keyframe_t = int(new_keyframe), float(t)
            pkt.new_keyframe_flow = self.fe.keyframe_flow
            init = self._initial_depth()
            if observed is not None:  # RGB-D: start from the measurement where there is one
                if np.any(observed > 0) and self.state is None:
                    init = np.full(init.shape, float(np.median(observed[observed > 0])))
                init = np.where(observed > 0, observed, init)
                pkt.observed_depth = observed.astype(np.float32)
            pkt.new_keyframe_depth = init.astype(np.float32)
        self.pending = []
        return pkt

    def _send(self, packet: DenseFactorPacketPayload, t: float | None = None) -> StatePayload:
        packet.header = Header("factors", self.sent, packet.header.stamp if t is None else float(t))
        self.sent += 1
        return self.exchange(packet)
