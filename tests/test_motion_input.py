"""The update operator's motion input (induced flow + residual of the previous targets) and the upgrade of
checkpoints trained with the flow-only input."""

from __future__ import annotations

import torch

from frontend.clip_solver import FLOW_CLAMP, motion_input
from frontend.net.config import TINY_NET as TINY
from frontend.net.model import DVINet
from frontend.net.update import MOTION_CHANNELS, upgrade_state_dict
from frontend.train.trainer import STAGE_TRAINABLE, TrainConfig, Trainer, load_model

KEY = "update.flow_enc.0.weight"


def test_motion_input_is_flow_then_residual_clamped():
    g = torch.Generator().manual_seed(0)
    coords0 = torch.rand(4, 5, 2, generator=g)
    coords1 = torch.rand(3, 4, 5, 2, generator=g)
    target = coords1 + torch.rand(3, 4, 5, 2, generator=g)
    m = motion_input(coords0, coords1, target)
    assert m.shape == (3, MOTION_CHANNELS, 4, 5)
    assert torch.allclose(m[:, :2], (coords1 - coords0).permute(0, 3, 1, 2))
    assert torch.allclose(m[:, 2:], (target - coords1).permute(0, 3, 1, 2))
    assert torch.equal(motion_input(coords0, coords1)[:, 2:], torch.zeros(3, 2, 4, 5))  # no targets yet
    far = motion_input(coords0, coords1 + 1e3, coords1 - 1e3)
    assert far.abs().max() == FLOW_CLAMP


def _old_state(model: DVINet) -> dict:
    """The state dict a flow-only network of the same weights would have had."""
    sd = dict(model.state_dict())
    sd[KEY] = sd[KEY][:, :2].clone()
    return sd


def test_upgraded_old_weights_compute_what_the_old_network_did():
    torch.manual_seed(0)
    old = DVINet(TINY)
    sd = _old_state(old)
    new = DVINet(TINY)
    new.load_state_dict(upgrade_state_dict(sd))
    assert torch.equal(new.state_dict()[KEY][:, 2:], torch.zeros_like(new.state_dict()[KEY][:, 2:]))
    E, h, w = 3, 6, 8
    g = torch.Generator().manual_seed(1)
    net, inp = torch.randn(E, TINY.hidden, h, w, generator=g), torch.randn(E, TINY.cdim, h, w, generator=g)
    corr = torch.randn(E, TINY.corr_channels, h, w, generator=g)
    flow = torch.randn(E, 2, h, w, generator=g)
    with torch.no_grad():
        a = new.update(net, inp, corr, torch.cat([flow, torch.zeros_like(flow)], 1))
        b = new.update(net, inp, corr, torch.cat([flow, 5 * torch.randn(E, 2, h, w, generator=g)], 1))
        # the old operator: its flow encoder's first layer saw the flow channels only
        ref = torch.nn.functional.conv2d(flow, sd[KEY], sd["update.flow_enc.0.bias"], padding=3)
        got = new.update.flow_enc[0](torch.cat([flow, torch.randn(E, 2, h, w, generator=g)], 1))
    for x, y in zip(a, b):
        assert torch.equal(x, y)  # the residual channels have no effect until trained
    assert torch.allclose(ref, got, atol=1e-6)


def test_current_weights_pass_through_unchanged():
    m = DVINet(TINY)
    sd = m.state_dict()
    assert torch.equal(upgrade_state_dict(sd)[KEY], sd[KEY])


def test_an_old_run_resumes_with_padded_optimiser_moments(tmp_path):
    cfg = dict(stage=1, steps=2, width=64, height=48, frames=3, iters=2, edge_radius=1, checkpoint_every=1)
    torch.manual_seed(0)
    Trainer(tmp_path / "run", TrainConfig(**cfg), TINY).run(max_steps=1, progress=False)
    path = tmp_path / "run" / "last.pt"
    ck = torch.load(path, weights_only=False)
    names = [n for n, p in DVINet(TINY).named_parameters() if n.startswith(STAGE_TRAINABLE[1])]
    idx = names.index(KEY)
    ck["model"][KEY] = ck["model"][KEY][:, :2].clone()  # make it a flow-only run
    for name in ("exp_avg", "exp_avg_sq"):
        ck["optimizer"]["state"][idx][name] = ck["optimizer"]["state"][idx][name][:, :2].clone()
    torch.save(ck, path)
    torch.save(ck, tmp_path / "old.pt")
    model, _ = load_model(tmp_path / "old.pt")  # an old checkpoint loads for inference
    assert model.state_dict()[KEY].shape[1] == MOTION_CHANNELS
    tr = Trainer(tmp_path / "run", TrainConfig(**cfg), TINY)
    assert tr.step == 1
    p = dict(tr.model.named_parameters())[KEY]
    assert p.shape[1] == MOTION_CHANNELS
    st = tr.opt.state[p]
    assert st["exp_avg"].shape == p.shape and torch.equal(st["exp_avg"][:, 2:], torch.zeros_like(p[:, 2:]))
    tr.run(progress=False)  # trains on
    assert tr.step == 2
