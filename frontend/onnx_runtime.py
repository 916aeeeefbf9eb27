"""ONNX export of the encoders and the update operator, and an onnxruntime model with DVINet's interface.

The correlation pyramid (all-pairs volumes and a windowed gather) stays in torch: it has no weights, so
exporting it gains nothing. ``OnnxDVINet`` therefore offers the same
``encode`` / ``correlation`` / ``update`` calls as :class:`frontend.net.model.DVINet` and plugs into
:func:`frontend.clip_solver.run_clip` unchanged.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from .net.config import NetConfig
from .net.corr import CorrPyramid
from .net.model import DVINet, Encoded
from .net.update import MOTION_CHANNELS

OPSET = 17
ENCODER_FILE = "encoder.onnx"
UPDATE_FILE = "update.onnx"


class _EncoderGraph(nn.Module):
    def __init__(self, model: DVINet):
        super().__init__()
        self.model = model

    def forward(self, images):
        e = self.model.encode(images, appearance=True)
        return e.fmap, e.net0, e.inp, e.app


class _UpdateGraph(nn.Module):
    def __init__(self, model: DVINet):
        super().__init__()
        self.update = model.update

    def forward(self, net, inp, corr, motion):
        return self.update(net, inp, corr, motion)


def export_onnx(model: DVINet, out_dir: str | Path, height: int, width: int) -> tuple[Path, Path]:
    """Write ``encoder.onnx`` and ``update.onnx`` (dynamic batch / edge count and image size)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    c = model.cfg
    img = torch.rand(2, 1, height, width)
    enc_path, upd_path = out / ENCODER_FILE, out / UPDATE_FILE
    with torch.no_grad():
        torch.onnx.export(_EncoderGraph(model), (img,), str(enc_path), opset_version=OPSET, dynamo=False,
                          input_names=["images"], output_names=["fmap", "net0", "inp", "app"],
                          dynamic_axes={"images": {0: "n", 2: "H", 3: "W"}, "fmap": {0: "n", 2: "h", 3: "w"},
                                        "net0": {0: "n", 2: "h", 3: "w"}, "inp": {0: "n", 2: "h", 3: "w"},
                                        "app": {0: "n", 2: "H", 3: "W"}})
        h, w = height // 8, width // 8
        args = (torch.rand(3, c.hidden, h, w), torch.rand(3, c.cdim, h, w), torch.rand(3, c.corr_channels, h, w),
                torch.rand(3, MOTION_CHANNELS, h, w))
        dyn = {0: "e", 2: "h", 3: "w"}
        torch.onnx.export(_UpdateGraph(model), args, str(upd_path), opset_version=OPSET, dynamo=False,
                          input_names=["net", "inp", "corr", "motion"],
                          output_names=["net_out", "delta", "w_r", "w_f", "w_u"],
                          dynamic_axes={"net": dyn, "inp": dyn, "corr": dyn, "motion": dyn, "net_out": dyn,
                                        "delta": dyn, "w_r": dyn, "w_f": dyn, "w_u": {0: "e"}})
    return enc_path, upd_path


class OnnxDVINet:
    """onnxruntime inference with DVINet's interface (CPU execution provider by default)."""

    def __init__(self, onnx_dir: str | Path, cfg: NetConfig, providers: list[str] | None = None):
        import onnxruntime as ort

        self.cfg = cfg
        d = Path(onnx_dir)
        providers = providers or ["CPUExecutionProvider"]
        self._enc = ort.InferenceSession(str(d / ENCODER_FILE), providers=providers)
        self._upd = ort.InferenceSession(str(d / UPDATE_FILE), providers=providers)
        names = [i.name for i in self._upd.get_inputs()]
        if "motion" not in names:
            raise ValueError(f"{d / UPDATE_FILE} takes {names}: exported by an older version (flow-only motion "
                             "input); export it again from the checkpoint (dvi-slam export-onnx)")

    def encode(self, images: torch.Tensor, appearance: bool = True) -> Encoded:
        fmap, net0, inp, app = self._enc.run(None, {"images": images.detach().cpu().numpy().astype(np.float32)})
        t = torch.from_numpy
        return Encoded(t(fmap), t(net0), t(inp), t(app) if appearance else None)

    def correlation(self, enc: Encoded, ii: torch.Tensor, jj: torch.Tensor) -> CorrPyramid:
        return CorrPyramid(enc.fmap[ii], enc.fmap[jj], self.cfg.corr_levels, self.cfg.corr_radius)

    @property
    def update(self) -> "_OrtUpdate":
        return _OrtUpdate(self._upd)


class _OrtUpdate:
    """The update operator's call interface over an onnxruntime session (the exported graph takes the whole
    input, so there are no precomputed static terms)."""

    def __init__(self, session):
        self._session = session

    def static_terms(self, inp: torch.Tensor) -> None:
        return None

    def __call__(self, net, inp, corr, motion, static=None):
        feeds = {k: v.detach().cpu().numpy().astype(np.float32)
                 for k, v in (("net", net), ("inp", inp), ("corr", corr), ("motion", motion))}
        return tuple(torch.from_numpy(o) for o in self._session.run(None, feeds))
