"""The paper's Q-network: layer shapes, the unfolded convolutions against torch's, one forward
for K agents, and the export of one agent's network to the TorchRL actor."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from lcbench.agents.network import (
    LaneChangeQNet,
    StackedQNet,
    _RowWindows,
    fold_row_windows,
    grid_windows,
    make_actor,
    network_of,
    packed,
    parameters,
    row_width,
    stacked_forward,
    stacked_params,
    unfolded_grid_windows,
    unpacked,
)
from lcbench.agents.policies import greedy_policy


def plain_forward(net: LaneChangeQNet, grid: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
    """The network written with torch's own convolutions on the module's weights."""
    h = net.conv(grid[:, None])  # Conv2d, ReLU, ..., Flatten
    return net.head(torch.cat([h, ego], dim=-1))


def keras_forward(net: LaneChangeQNet, grid: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
    """The published code's network with torch's convolutions: conv1 channels_first, conv2 and
    conv3 channels_last (their input is conv1's (64, 42, 2) read as 64 x 42 x 2 channels),
    flattened in Keras' (row, column, channel) order."""
    conv1, conv2, conv3 = (m for m in net.conv if isinstance(m, torch.nn.Conv2d))
    h = torch.relu(conv1(grid[:, None]))  # b, 64, 42, 2 (channels_first)
    h = torch.relu(conv2(h.permute(0, 3, 1, 2)))  # NCHW of the (64, 42) image of 2 channels
    h = torch.relu(conv3(h))  # b, 3, 61, 41
    assert h.shape[1:] == (3, 61, 41)
    flat = h.permute(0, 2, 3, 1).reshape(len(grid), -1)
    assert flat.shape[1] == 7503
    return net.head(torch.cat([flat, ego], dim=-1))


def test_network_has_the_paper_layer_shapes():
    net = LaneChangeQNet()
    convs = [m for m in net.conv if isinstance(m, torch.nn.Conv2d)]
    assert [tuple(c.weight.shape) for c in convs] == [(64, 1, 4, 2), (64, 64, 4, 2), (3, 64, 1, 1)]
    assert all(c.stride == (1, 1) and c.padding == (0, 0) for c in convs)
    dense = [m for m in net.head if isinstance(m, torch.nn.Linear)]
    assert [(d.in_features, d.out_features) for d in dense] == [(117 + 3, 256), (256, 64), (64, 3)]
    x = torch.zeros(5, 1, 45, 3)
    shapes = []
    for layer in net.conv:
        x = layer(x)
        shapes.append(tuple(x.shape[1:]))
    assert shapes[0] == (64, 42, 2) and shapes[2] == (64, 39, 1) and shapes[4] == (3, 39, 1)
    assert shapes[-1] == (117,)
    assert net(torch.zeros(5, 45, 3), torch.zeros(5, 3)).shape == (5, 3)


@pytest.mark.parametrize("batch", [1, 16])
def test_the_unfolded_network_equals_torch_convolutions_forward_and_backward(batch):
    net = LaneChangeQNet()
    grid, ego = torch.rand(batch, 45, 3) * 2 - 1, torch.rand(batch, 3)
    ours, theirs = net(grid, ego), plain_forward(net, grid, ego)
    torch.testing.assert_close(ours, theirs)
    params = list(net.parameters())
    for a, b in zip(
        torch.autograd.grad(ours.square().sum(), params),
        torch.autograd.grad(theirs.square().sum(), params),
        strict=True,
    ):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("batch", [1, 8])
def test_the_keras_network_is_the_published_codes_forward_and_backward(batch):
    net = LaneChangeQNet("keras_as_run")
    assert tuple(net.conv[2].weight.shape) == (64, 2, 4, 2)
    assert net.head[0].in_features == 7503 + 3
    assert all(not b.any() for name, b in net.named_parameters() if name.endswith("bias"))
    grid, ego = torch.rand(batch, 45, 3) * 2 - 1, torch.rand(batch, 3)
    ours, theirs = net(grid, ego), keras_forward(net, grid, ego)
    torch.testing.assert_close(ours, theirs)
    params = list(net.parameters())
    for a, b in zip(
        torch.autograd.grad(ours.square().sum(), params),
        torch.autograd.grad(theirs.square().sum(), params),
        strict=True,
    ):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("name", ["paper", "keras_as_run"])
def test_every_parameter_of_every_agent_starts_on_a_64_byte_boundary(name):
    """As a tensor of its own does: the flat layout pads between parameters and rows
    (network.ALIGN), packs to the checkpoint's format and back, and keeps its padding zero."""
    nets = [LaneChangeQNet(name) for _ in range(3)]
    stacked = StackedQNet.from_nets(nets)
    assert stacked.flat.shape == (3, row_width(name))
    assert row_width(name) % 32 == 0 and row_width(name) - parameters(name) < 16 * 13
    for view in stacked.params.values():
        assert [view[k].data_ptr() % 64 for k in range(3)] == [0, 0, 0]
    for k, net in enumerate(nets):
        row = packed(stacked.flat[k], name)
        assert row.shape == (parameters(name),)
        assert torch.equal(row, torch.cat([v.reshape(-1) for v in stacked_params(net).values()]))
        assert torch.equal(unpacked(row, name), stacked.flat[k])
    grid, ego = torch.rand(3, 2, 45, 3), torch.rand(3, 2, 3)
    grads = torch.autograd.grad(stacked(grid, ego).square().sum(), list(stacked.params.values()))
    flat = stacked.flat_grad(list(grads))
    assert flat.shape == stacked.flat.shape
    padding = torch.ones(row_width(name), dtype=torch.bool)
    padding[unpacked(torch.zeros(parameters(name)) + 1, name) == 1] = False
    assert int(padding.sum()) == row_width(name) - parameters(name)
    assert not stacked.flat[:, padding].any() and not flat[:, padding].any()


@pytest.mark.parametrize("batch", [1, 3, 16])
@pytest.mark.parametrize("name", ["paper", "keras_as_run"])
def test_an_agents_q_values_do_not_depend_on_its_place_among_the_k(name, batch):
    """Agent k of a stack computes its own module's bits, whatever k (seen to differ on an AMD
    EPYC in the last place for one-row products before the flat layout was aligned)."""
    torch.set_num_threads(1)
    nets = [LaneChangeQNet(name) for _ in range(3)]
    stacked = StackedQNet.from_nets(nets)
    grid, ego = torch.rand(3, batch, 45, 3), torch.rand(3, batch, 3)
    q = stacked(grid, ego)
    for k, net in enumerate(nets):
        assert torch.equal(q[k], net(grid[k], ego[k]))


def test_k_keras_networks_stack_and_export_and_the_policy_knows_them():
    torch.set_num_threads(1)
    nets = [LaneChangeQNet("keras_as_run") for _ in range(2)]
    stacked = StackedQNet.from_nets(nets)
    grid, ego = torch.rand(2, 3, 45, 3), torch.rand(2, 3, 3)
    q = stacked(grid, ego)
    for k, net in enumerate(nets):
        assert torch.equal(q[k], net(grid[k], ego[k]))
        assert torch.equal(stacked.to_net(k).head[0].weight, net.head[0].weight)
    state = make_actor(stacked.to_net(1)).state_dict()
    assert network_of(state) == "keras_as_run"
    assert network_of(make_actor().state_dict()) == "paper"
    act = greedy_policy(state)
    obs = {"grid": grid[1, 0].numpy(), "ego": ego[1, 0].numpy()}
    assert act(obs) == int(q[1, 0].argmax())


def test_row_windows_and_their_backward_equal_autograds():
    h = torch.randn(16, 42, 128, requires_grad=True)
    grad = torch.randn(16, 39, 512)
    plain = h.unfold(1, 4, 1).transpose(2, 3).reshape(16, 39, 512)  # window: 4 rows x 128
    windows = _RowWindows.apply(h)
    assert torch.equal(windows, plain)
    (expected,) = torch.autograd.grad(plain, h, grad)
    (got,) = torch.autograd.grad(windows, h, grad)
    torch.testing.assert_close(got, expected)


def _with_signed_zeros(shape: tuple[int, ...], seed: int) -> torch.Tensor:
    """Random floats of every magnitude, a third of them +0.0 or -0.0 (ReLU's gradients)."""
    g = torch.Generator().manual_seed(seed)
    values = torch.randn(shape, generator=g) * 10.0 ** torch.randint(-30, 30, shape, generator=g)
    zeros = torch.rand(shape, generator=g)
    values[zeros < 0.15] = 0.0
    values[(zeros >= 0.15) & (zeros < 0.3)] = -0.0
    return values


@pytest.mark.parametrize("n", [1, 3, 80])
def test_the_compiled_fold_adds_as_the_shifted_adds_do_bitwise(n):
    grad = _with_signed_zeros((n, 39, 512), n)
    expected = fold_row_windows(grad)
    got = _RowWindows.backward(None, grad)
    assert got.shape == expected.shape == (n, 42, 128)
    assert torch.equal(got.view(torch.int32), expected.view(torch.int32))  # zeros' signs too
    strided = torch.cat([grad, grad], dim=2)[:, :, ::2]  # a non-contiguous gradient
    assert torch.equal(_RowWindows.backward(None, strided), fold_row_windows(strided))


@pytest.mark.parametrize("n", [1, 5, 80])
def test_the_compiled_grid_windows_are_unfolds(n):
    grid = _with_signed_zeros((n, 45, 3), n)
    expected = unfolded_grid_windows(grid)
    got = grid_windows(grid)
    assert got.shape == (n, 42, 2, 8) and got.is_contiguous()
    assert torch.equal(got.view(torch.int32), expected.view(torch.int32))
    assert torch.equal(got[:, 5, 1].view(n, 4, 2), grid[:, 5:9, 1:3])  # rows 5-8, columns 1-2
    column = _with_signed_zeros((n, 45, 6), n)[:, :, ::2]  # a non-contiguous grid
    assert torch.equal(grid_windows(column), unfolded_grid_windows(column))


def test_k_networks_in_one_forward_are_each_agents_own():
    torch.set_num_threads(1)
    nets = [LaneChangeQNet() for _ in range(3)]
    stacked = StackedQNet.from_nets(nets)
    grid, ego = torch.rand(3, 8, 45, 3), torch.rand(3, 8, 3)
    q = stacked(grid, ego)
    for k, net in enumerate(nets):
        assert torch.equal(q[k], net(grid[k], ego[k]))  # the same arithmetic, bitwise
        exported = stacked.to_net(k)
        pairs = zip(exported.state_dict().items(), net.state_dict().values(), strict=True)
        for (name, a), b in pairs:
            assert torch.equal(a, b), name


def test_an_agent_loaded_into_the_stack_is_that_network():
    stacked = StackedQNet.from_nets([LaneChangeQNet(), LaneChangeQNet()])
    other = LaneChangeQNet()
    stacked.load_net(1, other)
    grid, ego = torch.rand(1, 4, 45, 3), torch.rand(1, 4, 3)
    params = {name: p[1:2] for name, p in stacked.params.items()}
    assert torch.equal(stacked_forward(params, grid, ego)[0], other(grid[0], ego[0]))


def test_actor_is_greedy_over_q_values():
    actor = make_actor()
    td = actor(TensorDict(grid=torch.rand(4, 45, 3), ego=torch.rand(4, 3), batch_size=[4]))
    assert torch.equal(td["action"], td["action_value"].argmax(-1))
    assert td["action"].dtype == torch.int64


@pytest.mark.parametrize("network", ["paper", "keras_as_run"])
@pytest.mark.parametrize("batch", [1, 16])
def test_an_agents_gradients_do_not_depend_on_k_on_dense_inputs(network, batch):
    """Real grids are mostly zeros, which hides rounding: on dense inputs one batched product
    over K agents for the Keras head.0's input gradient (one row each) rounded differently
    from K = 1 on an AMD EPYC, so the code learner's seed depended on K."""
    nets = []
    for seed in range(3):
        torch.manual_seed(seed)
        nets.append(LaneChangeQNet(network))
    g = torch.Generator().manual_seed(0)
    grid, ego = torch.rand(3, batch, 45, 3, generator=g), torch.rand(3, batch, 3, generator=g)
    together, alone = StackedQNet.from_nets(nets), StackedQNet.from_nets(nets[1:2])
    q_together, q_alone = together(grid, ego), alone(grid[1:2], ego[1:2])
    assert torch.equal(q_together[1], q_alone[0])
    grads_together = torch.autograd.grad(q_together.square().sum(), list(together.params.values()))
    grads_alone = torch.autograd.grad(q_alone.square().sum(), list(alone.params.values()))
    for name, a, b in zip(together.params, grads_together, grads_alone, strict=True):
        assert torch.equal(a[1], b[0]), name
