"""State kicks (training augmentation against the GRU anchoring on its own state)."""

from __future__ import annotations

import torch

from frontend import lie_torch as lie
from frontend.clip_solver import run_clip
from frontend.net.config import TINY_NET as TINY
from frontend.net.model import DVINet
from frontend.train.data import synthetic_clip
from frontend.train.state_noise import KICK_POSE_M, StateKicks, kick_state
from frontend.train.trainer import TrainConfig, Trainer


def _state(n=5, h=4, w=6):
    G = lie.retract(torch.eye(4).expand(n, 4, 4), 0.1 * torch.randn(n, 6, generator=torch.Generator().manual_seed(0)))
    return G, torch.full((n, h, w), 0.5)


def test_kick_keeps_the_gauge_and_is_a_function_of_the_seed():
    G, d = _state()
    G1, d1 = kick_state(G, d, 2, torch.Generator().manual_seed(3), 1.0)
    G2, d2 = kick_state(G, d, 2, torch.Generator().manual_seed(3), 1.0)
    assert torch.equal(G1, G2) and torch.equal(d1, d2)
    assert torch.equal(G1[:2], G[:2])  # fixed poses untouched
    moved = (lie.inv(G1)[2:, :3, 3] - lie.inv(G)[2:, :3, 3]).norm(dim=-1)
    assert (moved > 1e-4).all() and (moved < 6 * KICK_POSE_M).all()
    assert (d1 > 0).all() and not torch.equal(d1, d) and torch.equal(d, torch.full_like(d, 0.5))  # input kept
    # a smaller scale gives a proportionally smaller kick from the same draws
    Gs, _ = kick_state(G, d, 2, torch.Generator().manual_seed(3), 0.1)
    small = (lie.inv(Gs)[2:, :3, 3] - lie.inv(G)[2:, :3, 3]).norm(dim=-1)
    assert torch.allclose(small, 0.1 * moved, rtol=0.05)


def test_kicks_only_in_eligible_iterations_and_stream_independent_of_state():
    G, d = _state()
    kicks = StateKicks(prob=1.0, n_fixed=2, iters=10, gen=torch.Generator().manual_seed(0), quiet_last=4)
    changed = [not torch.equal(kicks(it, G, d)[0], G) for it in range(10)]
    assert changed == [False] + [True] * 5 + [False] * 4
    never = StateKicks(prob=0.0, n_fixed=2, iters=10, gen=torch.Generator().manual_seed(0))
    assert all(torch.equal(never(it, G, d)[0], G) for it in range(10))
    # the same seed kicks a different state by the same twists (the draws do not depend on the state)
    a = StateKicks(0.5, 2, 10, torch.Generator().manual_seed(7))
    b = StateKicks(0.5, 2, 10, torch.Generator().manual_seed(7))
    G_other = lie.retract(G, torch.full((5, 6), 0.05))
    for it in range(10):
        ka, kb = a(it, G, d)[0], b(it, G_other, d)[0]
        assert torch.allclose(ka @ lie.inv(G), kb @ lie.inv(G_other), atol=1e-5)


def test_run_clip_applies_the_hook_at_the_start_of_each_iteration():
    torch.manual_seed(0)
    m = DVINet(TINY).eval()
    clip = synthetic_clip(11, 64, 48, n_frames=3, edge_radius=1)
    seen = []

    def to_ground_truth(it, G, disps):
        seen.append(it)
        return clip.G_gt.clone(), disps

    with torch.no_grad():
        plain = run_clip(m, clip.images, clip.intr, clip.G0, clip.disps0, clip.ii, clip.jj, 2, 3)
        hooked = run_clip(m, clip.images, clip.intr, clip.G0, clip.disps0, clip.ii, clip.jj, 2, 3,
                          perturb=to_ground_truth)
    assert seen == [0, 1, 2]
    # the hook's state is what the iteration starts from: the free pose starts at ground truth, not G0
    err = lambda G: float((lie.inv(G)[2:, :3, 3] - lie.inv(clip.G_gt)[2:, :3, 3]).norm())  # noqa: E731
    assert err(hooked.states[0].G) < err(plain.states[0].G)


def test_training_with_kicks_resumes_exactly_and_differs_from_without(tmp_path, whole_and_resumed):
    cfg = dict(stage=1, steps=2, width=64, height=48, frames=3, iters=6, edge_radius=1, checkpoint_every=1,
               state_noise=1.0)
    a, b2, _ = whole_and_resumed(cfg, 1)
    for (na, pa), (_, pb) in zip(a.model.state_dict().items(), b2.model.state_dict().items()):
        assert torch.equal(pa, pb), na
    torch.manual_seed(0)
    c = Trainer(tmp_path / "c", TrainConfig(**{**cfg, "state_noise": 0.0}), TINY)
    c.run(progress=False)
    assert any(not torch.equal(pa, pc) for pa, pc in zip(a.model.state_dict().values(),
                                                          c.model.state_dict().values()))


def test_a_kick_does_not_show_in_the_residual_input():
    torch.manual_seed(0)
    m = DVINet(TINY).eval()
    clip = synthetic_clip(11, 64, 48, n_frames=3, edge_radius=1)
    seen = []
    m.update.register_forward_pre_hook(lambda mod, args: seen.append(args[3].clone()))

    def kick_at_one(it, G, disps):
        return kick_state(G, disps, 2, torch.Generator().manual_seed(0), 1.0) if it == 1 else (G, disps)

    with torch.no_grad():
        res = run_clip(m, clip.images, clip.intr, clip.G0, clip.disps0, clip.ii, clip.jj, 2, 2, perturb=kick_at_one)
    s0 = res.states[0]
    resd_unkicked = (s0.target - s0.coords).permute(0, 3, 1, 2)
    assert torch.allclose(seen[1][:, 2:], resd_unkicked, atol=1e-4)
    # while the flow input does show the kicked state
    from frontend.projective import coords_grid

    flow_unkicked = (s0.coords - coords_grid(*s0.coords.shape[1:3])).permute(0, 3, 1, 2)
    assert (seen[1][:, :2] - flow_unkicked).abs().max() > 0.05
