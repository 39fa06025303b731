"""Flat parameters and the written-out Adam: same numbers as the per-tensor torch code paths."""

import copy
import math

import pytest
import torch
import torch.nn.functional as F

from cdrloa.agent import QNetwork
from cdrloa.agent.adam import FlatAdam
from cdrloa.agent.flat import FlatParameters


def net(seed: int = 0) -> QNetwork:
    torch.manual_seed(seed)
    return QNetwork((4, 9), 4)


def loss_of(model: QNetwork, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(32, 4, 9, generator=g)
    return F.smooth_l1_loss(model(obs).max(dim=1).values, torch.randn(32, generator=g))


def test_flattening_keeps_values_names_and_shares_storage():
    plain, flat_net = net(), net()
    before = copy.deepcopy(plain.state_dict())
    flat = FlatParameters(flat_net)
    after = flat_net.state_dict()
    assert before.keys() == after.keys()
    for k in before:
        assert torch.equal(before[k], after[k]), k
    assert flat.flat.numel() == sum(p.numel() for p in plain.parameters())
    with torch.no_grad():
        flat.flat.zero_()  # writes through to every module parameter
    assert all(not p.any() for p in flat_net.parameters())


def test_set_grad_from_equals_backward_and_overwrites():
    plain, flat_net = net(), net()
    flat = FlatParameters(flat_net)
    loss_of(plain).backward()
    flat.set_grad_from(loss_of(flat_net))
    flat.set_grad_from(loss_of(flat_net))  # overwritten, not accumulated
    expected = torch.cat([p.grad.reshape(-1) for p in plain.parameters()])
    assert torch.equal(flat.flat.grad, expected)


@pytest.mark.parametrize("max_norm", [1e-3, 1e3])
def test_clip_grad_norm_matches_torch(max_norm):
    plain, flat_net = net(), net()
    flat = FlatParameters(flat_net)
    loss_of(plain).backward()
    flat.set_grad_from(loss_of(flat_net))
    norm_torch = torch.nn.utils.clip_grad_norm_(list(plain.parameters()), max_norm)
    norm_flat = flat.clip_grad_norm_(max_norm)
    assert norm_flat == pytest.approx(float(norm_torch), rel=1e-5)
    expected = torch.cat([p.grad.reshape(-1) for p in plain.parameters()])
    torch.testing.assert_close(flat.flat.grad, expected, rtol=1e-5, atol=1e-9)
    after = float(torch.linalg.vector_norm(flat.flat.grad))
    if max_norm < norm_flat:
        assert after == pytest.approx(max_norm, rel=1e-4)  # clipped to the limit
    else:
        assert after == pytest.approx(norm_flat, rel=1e-6)  # untouched


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_clip_grad_norm_refuses_non_finite_gradients(bad):
    flat = FlatParameters(net())
    flat.flat.grad[3] = bad
    with pytest.raises(FloatingPointError, match=f"gradient norm of the QNetwork is {bad}"):
        flat.clip_grad_norm_(10.0)
    assert (flat.flat.grad[:3] == 0).all() and flat.flat.grad[3] != 0


@pytest.mark.parametrize(
    "detach",
    [
        lambda m: copy.deepcopy(m),
        lambda m: m.double().float(),
        lambda m: m.load_state_dict({k: v.clone() for k, v in m.state_dict().items()}, assign=True),
    ],
    ids=["deepcopy", "dtype round trip", "assign"],
)
def test_parameters_detached_from_the_flat_tensor_are_detected(detach):
    model = net()
    flat = FlatParameters(model)
    flat.set_grad_from(loss_of(model))  # attached: fine
    result = detach(model)
    copied = isinstance(result, QNetwork) and result is not model
    if copied:  # a deep copy of the module *and* of the FlatParameters that points into it
        clone = copy.deepcopy({"m": model, "f": flat})
        model, flat = clone["m"], clone["f"]
    with pytest.raises(RuntimeError, match="no longer share storage"):
        flat.set_grad_from(loss_of(model))
    with pytest.raises(RuntimeError, match="no longer share storage"):
        flat.copy_from(FlatParameters(net(1)))


def test_moves_that_keep_the_storage_shared_are_accepted():
    model = net()
    flat = FlatParameters(model)
    model.share_memory()  # moves flat's storage, with every view in it
    model.to("cpu").float().eval()
    other = net(3)
    model.load_state_dict(other.state_dict())  # copies into the views
    flat.set_grad_from(loss_of(model))  # no "no longer share storage" error
    assert torch.equal(flat.flat, torch.cat([p.detach().reshape(-1) for p in other.parameters()]))


def test_copy_and_lerp_update_the_whole_target_network():
    online_net, target_net = net(0), net(1)
    online, target = FlatParameters(online_net), FlatParameters(target_net)
    start = target.flat.detach().clone()
    target.lerp_towards(online, 0.25)
    torch.testing.assert_close(target.flat, start + 0.25 * (online.flat - start))
    target.copy_from(online)
    for p, t in zip(online_net.parameters(), target_net.parameters(), strict=True):
        assert torch.equal(p, t)


def test_flat_adam_is_bit_identical_to_torch_adam():
    plain, flat_net = net(), net()
    flat = FlatParameters(flat_net)
    reference = torch.optim.Adam(plain.parameters(), lr=3e-3, foreach=False)
    ours = FlatAdam(flat.flat, lr=3e-3)
    for i in range(20):
        reference.zero_grad()
        loss_of(plain, seed=i).backward()
        reference.step()
        flat.set_grad_from(loss_of(flat_net, seed=i))
        ours.step()
    for p, q in zip(plain.parameters(), flat_net.parameters(), strict=True):
        assert torch.equal(p, q)
    assert ours.steps == 20


def test_flat_adam_state_round_trip_and_errors():
    model = net()
    flat = FlatParameters(model)
    adam = FlatAdam(flat.flat, lr=1e-3)
    with pytest.raises(RuntimeError, match="param.grad"):
        FlatAdam(torch.zeros(3, requires_grad=True)).step()
    flat.set_grad_from(loss_of(model))
    adam.step()
    state = adam.state_dict()
    other = FlatAdam(FlatParameters(net()).flat, lr=5.0)
    other.load_state_dict(state)
    assert other.steps == 1 and other.lr == 1e-3
    assert torch.equal(other.exp_avg, adam.exp_avg)
    wrong = FlatAdam(torch.zeros(5, requires_grad=True))
    with pytest.raises(ValueError, match="exp_avg has shape"):
        wrong.load_state_dict(state)
    for kwargs, field in [
        ({"lr": 0}, "lr"),
        ({"betas": (0.9, 1.0)}, "betas"),
        ({"eps": -1}, "eps"),
    ]:
        with pytest.raises(ValueError, match=field):
            FlatAdam(torch.zeros(2, requires_grad=True), **kwargs)
