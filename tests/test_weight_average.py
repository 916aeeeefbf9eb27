"""The weight average (``ema_decay``): its update rule, exact resume, and who uses it."""

from __future__ import annotations

import pytest
import torch

from frontend.net.config import TINY_NET as TINY
from frontend.train.trainer import TrainConfig, Trainer, load_model
from frontend.train.weight_average import EMA_KEY, WeightAverage, checkpoint_weights

RUN = dict(stage=1, steps=3, width=64, height=48, frames=3, iters=2, edge_radius=1, checkpoint_every=1)


def test_update_is_the_exponential_average():
    net = torch.nn.Linear(3, 2)
    avg = WeightAverage(net, 0.75, updates=100)  # past the warm-up: the plain decay
    w0 = net.weight.detach().clone()
    with torch.no_grad():
        net.weight.add_(4.0)
    avg.update(net)
    assert torch.allclose(avg.state_dict()["weight"], w0 + 1.0)  # 0.75 * w0 + 0.25 * (w0 + 4)
    avg.update(net)
    assert torch.allclose(avg.state_dict()["weight"], w0 + 1.75)
    for bad in (0.0, 1.0, -0.5):
        with pytest.raises(ValueError, match="ema_decay"):
            WeightAverage(net, bad)
    with pytest.raises(ValueError, match="does not fit"):
        avg.load_state_dict({"weight": w0})


def test_a_young_average_follows_the_weights():
    net = torch.nn.Linear(3, 2)
    avg = WeightAverage(net, 0.999)
    assert avg.current_decay() == pytest.approx(0.1)  # (1 + 0) / (10 + 0)
    w0 = net.weight.detach().clone()
    with torch.no_grad():
        net.weight.add_(1.0)
    for _ in range(100):
        avg.update(net)
    assert avg.updates == 100 and avg.current_decay() == pytest.approx(101 / 110)
    assert torch.allclose(avg.state_dict()["weight"], w0 + 1.0, atol=1e-6)  # the start is forgotten
    avg.load_state_dict(avg.state_dict())  # an average saved without its count: at the full decay
    assert avg.current_decay() == 0.999


def test_average_resumes_exactly_and_is_what_inference_loads(tmp_path, whole_and_resumed):
    a, b2, _ = whole_and_resumed(dict(RUN, ema_decay=0.5), 2)
    ea, eb = a.ema.state_dict(), b2.ema.state_dict()
    for k in ea:
        assert torch.equal(ea[k], eb[k]), k
    raw = a.model.state_dict()
    moved = [k for k in raw if raw[k].is_floating_point() and not torch.equal(raw[k], ea[k])]
    assert moved, "after three steps the average differs from the raw weights"

    ck = torch.load(tmp_path / "whole" / "last.pt", weights_only=False)
    assert EMA_KEY in ck
    model, _ = load_model(tmp_path / "whole" / "last.pt")
    raw_model, _ = load_model(tmp_path / "whole" / "last.pt", averaged=False)
    k = moved[0]
    assert torch.equal(model.state_dict()[k], ea[k])
    assert torch.equal(raw_model.state_dict()[k], raw[k])
    # the next stage starts from the average
    s2 = Trainer(tmp_path / "s2", TrainConfig(**{**RUN, "stage": 2, "init_from": str(tmp_path / "whole" / "last.pt")}),
                 TINY)
    assert torch.equal(s2.model.state_dict()[k], ea[k])


def test_a_run_without_average_starts_one_from_its_weights(tmp_path):
    torch.manual_seed(0)
    Trainer(tmp_path / "r", TrainConfig(**RUN), TINY).run(max_steps=1, progress=False)
    ck = torch.load(tmp_path / "r" / "last.pt", weights_only=False)
    assert ck.get(EMA_KEY) is None and checkpoint_weights(ck) is ck["model"]
    t = Trainer(tmp_path / "r", TrainConfig(**RUN, ema_decay=0.9), TINY)
    for k, v in t.model.state_dict().items():
        assert torch.equal(t.ema.state_dict()[k], v), k


def test_validation_logs_each_check_and_keeps_the_best_checkpoint(tmp_path, whole_and_resumed):
    import csv

    # interrupted and resumed: the same checks, the same numbers (asserted below)
    a, _, _ = whole_and_resumed(dict(RUN, ema_decay=0.5, validate_every=1, validate_clips=2), 2)
    rows = list(csv.DictReader(open(tmp_path / "whole" / "val.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3] and all(r["averaged"] == "1" for r in rows)
    errs = [float(r["pose_err_final"]) for r in rows]
    best = torch.load(tmp_path / "whole" / "best.pt", weights_only=False)
    assert best["step"] == int(rows[errs.index(min(errs))]["step"])
    assert (tmp_path / "resumed" / "val.csv").read_text() == (tmp_path / "whole" / "val.csv").read_text()
    rng = torch.get_rng_state()
    a._validate()
    assert torch.equal(rng, torch.get_rng_state())  # validating leaves the training's random stream alone


def test_config_overrides_reach_nested_options_and_reject_unknown_ones():
    from frontend.train.trainer import apply_overrides, train_config_from

    base = {"lr": 1e-4, "losses": {"target_flow": 1.0}}
    got = apply_overrides(base, ["losses.target_flow=3", "validate_every=250", "autocast=off"])
    assert got == {"lr": 1e-4, "losses": {"target_flow": 3}, "validate_every": 250, "autocast": "off"}
    assert base["losses"]["target_flow"] == 1.0  # the input is left alone
    cfg = train_config_from(got)
    assert cfg.losses.target_flow == 3 and cfg.validate_every == 250
    assert train_config_from({"autocast": False}).autocast == "off"  # what YAML makes of ``autocast: off``
    with pytest.raises(ValueError, match="KEY=VALUE"):
        apply_overrides(base, ["lr"])
    with pytest.raises(ValueError, match="unknown loss"):
        train_config_from(apply_overrides(base, ["losses.target_flw=3"]))
    with pytest.raises(ValueError, match="unknown training option"):
        train_config_from(apply_overrides(base, ["validate_evry=3"]))


def test_a_resume_keeps_the_runs_loss_weights(tmp_path):
    from frontend.train.losses import LossWeights

    torch.manual_seed(0)
    Trainer(tmp_path / "r", TrainConfig(**RUN, losses=LossWeights(target_flow=3.0)), TINY).run(max_steps=1,
                                                                                               progress=False)
    t = Trainer(tmp_path / "r", TrainConfig(**RUN), TINY)  # resumed without the override
    assert t.cfg.losses.target_flow == 3.0
