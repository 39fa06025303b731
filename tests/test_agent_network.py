"""QNetwork: shapes, in-graph normalisation, dueling head, equivalence to Conv1d, ONNX export."""

import numpy as np
import pytest
import torch
from torch import nn

from cdrloa.agent import QNetwork


@pytest.mark.parametrize("obs_shape", [(4, 9), (1, 9), (7,), (2, 3, 4)])
def test_output_shape_for_any_observation_shape(obs_shape):
    net = QNetwork(obs_shape, 5)
    assert net(torch.zeros(3, *obs_shape)).shape == (3, 5)
    assert net(torch.zeros(1, *obs_shape)).shape == (1, 5)


def test_normalisation_is_inside_the_network():
    torch.manual_seed(0)
    scale = np.array([1, 2, 3, 4, 50, 50, 3.14, 10, 5], dtype=np.float32)
    offset = np.linspace(-1, 1, 9, dtype=np.float32)
    normed = QNetwork((4, 9), 4, obs_scale=scale, obs_offset=offset)
    plain = QNetwork((4, 9), 4)
    plain.load_state_dict({k: v for k, v in normed.state_dict().items() if "obs_" not in k}, False)
    x = torch.randn(6, 4, 9) * 10
    expected = plain((x - torch.from_numpy(offset)) / torch.from_numpy(scale))
    torch.testing.assert_close(normed(x), expected)
    assert "obs_scale" in normed.state_dict() and "obs_offset" in normed.state_dict()
    assert not torch.allclose(normed(x), plain(x))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"obs_scale": np.zeros(9)}, "obs_scale"),
        ({"obs_scale": np.ones(5)}, "obs_scale"),
        ({"obs_offset": [np.nan] * 9}, "obs_offset"),
        ({"conv_channels": (8,), "kernel_sizes": (2, 2)}, "same length"),
    ],
)
def test_bad_arguments_raise_naming_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        QNetwork((4, 9), 4, **kwargs)


def test_dueling_head_mean_q_equals_value():
    net = QNetwork((4, 9), 4, dueling=True)
    x = torch.randn(5, 4, 9)
    h = net.trunk(net.fusion(x))
    torch.testing.assert_close(net(x).mean(dim=1), net.value(h).squeeze(1))
    assert not hasattr(QNetwork((4, 9), 4, dueling=False), "value")


def test_temporal_conv_equals_conv1d_over_time_with_features_as_channels():
    net = QNetwork((4, 9), 4, conv_channels=(6,), kernel_sizes=(2,))
    layer = net.fusion[0]
    conv = nn.Conv1d(9, 6, 2)
    with torch.no_grad():
        # Linear weight columns are [frame i features, frame i+1 features]; Conv1d is (out, in, k).
        conv.weight.copy_(layer.linear.weight.reshape(6, 2, 9).permute(0, 2, 1))
        conv.bias.copy_(layer.linear.bias)
    x = torch.randn(3, 4, 9)
    torch.testing.assert_close(layer(x), conv(x.transpose(1, 2)).transpose(1, 2))
    assert net.state_dim == 3 * 6


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # legacy TorchScript exporter
def test_onnx_export_carries_normalisation(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    net = QNetwork((4, 9), 4, obs_scale=np.arange(1, 10), obs_offset=0.5).eval()
    path = tmp_path / "q.onnx"
    torch.onnx.export(
        net,
        (torch.zeros(1, 4, 9),),
        str(path),
        dynamo=False,
        opset_version=17,
        input_names=["obs"],
        output_names=["q"],
        dynamic_axes={"obs": {0: "batch"}, "q": {0: "batch"}},
    )
    x = np.random.default_rng(0).normal(size=(5, 4, 9)).astype(np.float32) * 5
    (q,) = ort.InferenceSession(str(path)).run(None, {"obs": x})
    with torch.no_grad():
        np.testing.assert_allclose(q, net(torch.from_numpy(x)).numpy(), rtol=1e-5, atol=1e-5)


def _mirror():
    from cdrloa.env.mirror import ObservationMirror

    # 5 features: 0 kept, 1 flips its sign, 2 <-> 4 swap, 3 kept; actions 0 <-> 1, 2 <-> 3
    return ObservationMirror((0, 1, 4, 3, 2), (1.0, -1.0, 1.0, 1.0, 1.0), (1, 0, 3, 2))


def test_a_mirror_symmetric_network_maps_a_mirrored_situation_onto_mirrored_actions():
    mirror = _mirror()
    torch.manual_seed(0)
    net = QNetwork((3, 5), 4, obs_scale=np.arange(1, 6), mirror=mirror).eval()
    x = torch.randn(8, 3, 5) * 3
    x_mirrored = torch.as_tensor(mirror.observations(x.numpy()))
    q, q_mirrored = net(x), net(x_mirrored)
    assert torch.equal(q_mirrored, q[:, list(mirror.action_order)])
    # it is the plain network's mean over the situation and its mirror image, mapped back
    plain = net.without_mirror()
    expected = 0.5 * (plain(x) + plain(x_mirrored)[:, list(mirror.action_order)])
    torch.testing.assert_close(q, expected)
    assert net.symmetric and not plain.symmetric
    torch.testing.assert_close(plain.with_mirror(mirror)(x), q, rtol=0, atol=0)
    assert not torch.allclose(plain(x), q)
    # same weights as a plain network: each loads the other's state dict
    assert net.state_dict().keys() == QNetwork((3, 5), 4).state_dict().keys()


def test_a_mirror_that_does_not_fit_the_network_is_refused():
    with pytest.raises(ValueError, match="the mirror maps 5 features and 4 actions"):
        QNetwork((3, 6), 4, mirror=_mirror())
    with pytest.raises(ValueError, match="the mirror maps 5 features"):
        QNetwork((15,), 4, mirror=_mirror())
