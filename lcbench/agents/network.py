"""The paper's Q-network (docs/paper.md) for one agent or K agents at once, and its TorchRL actor.

`LaneChangeQNet` is the network as a module (its parameters are the checkpoint's, named as
`nn.Conv2d`/`nn.Linear` name them). `StackedQNet` holds the parameters of K such networks in one
flat (K, W) tensor (each parameter on a 64-byte boundary, see `ALIGN`) and evaluates all K in
one pass, each on its own batch, with batched matrix products (`torch.baddbmm`): what makes K
seeds in one process cheaper than K processes. Both go through `stacked_forward`, so there is
one arithmetic path; a K = 1 module is the K = 1 case.

The convolutions are matrix products over unfolded windows (valid, stride 1; tested equal to
`nn.Conv2d`): at these sizes they beat oneDNN's convolution, and they batch over agents. On the
CPU the windows' copies and the row windows' backward are compiled loops (`window_kernels`),
the same values as the torch ops, which stay the path of other devices and dtypes. With
`kernels="fused"` the paper network's conv2 is instead one product of every row of conv1's
output with the kernel's four rows, summed shifted (`_ShiftedRows`): no 4x window copy, other
rounding (each output sums four 128-term products instead of one 512-term one).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import QValueActor

from lcbench.agents import window_kernels
from lcbench.names import KERNELS, NETWORKS, PRECISIONS

GRID_SHAPE = (45, 3)
N_ACTIONS = 3
CONV_OUT = 3 * (GRID_SHAPE[0] - 6) * (GRID_SHAPE[1] - 2)  # 3 x 39 x 1 = 117
# As Keras built it (docs/paper.md): only conv1 is channels_first, so conv2 and conv3 read its
# (64, 42, 2) output as a 64 x 42 image of 2 channels: 61 x 41 x 64, then 61 x 41 x 3.
KERAS_IMAGE = (64 - 3, (GRID_SHAPE[0] - 3) - 1)  # 61 x 41
KERAS_CONV_OUT = 3 * KERAS_IMAGE[0] * KERAS_IMAGE[1]  # 7,503


class LaneChangeQNet(nn.Module):
    """Convolutions over the 1 x 45 x 3 grid, the 3-vector joined after them, 256-64-3 head.

    `network="paper"` is the report's network; `"keras_as_run"` the published code's (conv2
    over 2 input channels, a 7,503-wide flatten, Keras' glorot-uniform weights and zero biases).
    The parameter names are the same; the shapes of conv.2 and head.0 differ.
    """

    def __init__(self, network: str = "paper") -> None:
        super().__init__()
        if network not in NETWORKS:
            raise ValueError(f"network {network!r} is not one of {NETWORKS}")
        self.network = network
        keras = network == "keras_as_run"
        self.conv = nn.Sequential(
            nn.Conv2d(1, 64, (4, 2)),
            nn.ReLU(),
            nn.Conv2d(2 if keras else 64, 64, (4, 2)),
            nn.ReLU(),
            nn.Conv2d(64, 3, (1, 1)),
            nn.ReLU(),
            nn.Flatten(),
        )
        self.head = nn.Sequential(
            nn.Linear((KERAS_CONV_OUT if keras else CONV_OUT) + 3, 256),
            nn.ReLU(),
            nn.Linear(256, 64),
            nn.ReLU(),
            nn.Linear(64, N_ACTIONS),
        )
        if keras:
            for name, param in self.named_parameters():
                if name.endswith("bias"):
                    nn.init.zeros_(param)
                else:
                    nn.init.xavier_uniform_(param)

    def forward(self, grid: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        batch = grid.shape[:-2]
        stacked = {name: p.unsqueeze(0) for name, p in stacked_params(self).items()}
        grid, ego = grid.reshape(1, -1, *GRID_SHAPE), ego.reshape(1, -1, 3)
        q = stacked_forward(stacked, grid, ego, self.network)
        return q.reshape(*batch, N_ACTIONS)


def layout(network: str = "paper") -> tuple[tuple[str, tuple[int, ...]], ...]:
    """Each parameter's name in LaneChangeQNet and shape in the stacked forward. The paper's
    conv2 windows are ordered (kh, kw, channel), so its weight is permuted to that order; the
    Keras conv2 windows are (channel, kh, kw), torch's own order."""
    keras = network == "keras_as_run"
    return (
        ("conv.0.weight", (64, 8)),
        ("conv.0.bias", (64,)),
        ("conv.2.weight", (64, 16 if keras else 512)),
        ("conv.2.bias", (64,)),
        ("conv.4.weight", (3, 64)),
        ("conv.4.bias", (3,)),
        ("head.0.weight", (256, (KERAS_CONV_OUT if keras else CONV_OUT) + 3)),
        ("head.0.bias", (256,)),
        ("head.2.weight", (64, 256)),
        ("head.2.bias", (64,)),
        ("head.4.weight", (N_ACTIONS, 64)),
        ("head.4.bias", (N_ACTIONS,)),
    )


LAYOUT = layout("paper")


def _to_stacked(name: str, value: torch.Tensor, network: str) -> torch.Tensor:
    if name == "conv.2.weight" and network == "paper":  # (out, c, kh, kw) -> (out, kh, kw, c)
        value = value.permute(0, 2, 3, 1)
    return value.reshape(dict(layout(network))[name])


def _from_stacked(name: str, value: torch.Tensor, like: torch.Tensor, network: str):
    if name == "conv.2.weight" and network == "paper":
        out, c, kh, kw = like.shape
        return value.reshape(out, kh, kw, c).permute(0, 3, 1, 2).contiguous()
    return value.reshape(like.shape)


def _tensor(net: nn.Module, name: str) -> torch.Tensor:
    """A weight by its dotted name, whether a parameter or, as TorchRL swaps target weights
    in, a plain tensor attribute."""
    owner, _, leaf = name.rpartition(".")
    return getattr(net.get_submodule(owner), leaf)


def stacked_params(net: LaneChangeQNet) -> dict[str, torch.Tensor]:
    """The module's weights in the stacked forward's layout (views where possible)."""
    return {
        name: _to_stacked(name, _tensor(net, name), net.network) for name, _ in layout(net.network)
    }


def network_of(state: dict[str, torch.Tensor]) -> str:
    """Which network a state dict (of the module or of its actor) holds, from head.0's width."""
    for name, value in state.items():
        if name.endswith("head.0.weight"):
            return "keras_as_run" if value.shape[1] == KERAS_CONV_OUT + 3 else "paper"
    raise ValueError("not a LaneChangeQNet state: no head.0.weight")


class _RowWindows(torch.autograd.Function):
    """The second convolution's input windows: h (n, 42, 128) -> (n, 39, 512), each window the
    4 rows r..r+3 of (2 columns x 64 channels), with a cheap backward (four shifted adds of
    contiguous row blocks instead of autograd's `unfold_backward`)."""

    @staticmethod
    def forward(ctx, h: torch.Tensor) -> torch.Tensor:
        rows = h.shape[1] - 3
        return torch.cat([h[:, k : k + rows] for k in range(4)], dim=2)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        n, rows, width = grad.shape
        if _compiled(grad):
            grad = grad.contiguous()
            out = grad.new_empty(n, rows + 3, width // 4)
            window_kernels.fold_row_windows(grad.numpy(), out.numpy())
            return out
        return fold_row_windows(grad)


def fold_row_windows(grad: torch.Tensor) -> torch.Tensor:
    """`_RowWindows`' backward in torch ops (any device; the compiled one adds the same terms
    in the same order)."""
    n, rows, width = grad.shape
    blocks = grad.view(n, rows, 4, width // 4)
    out = grad.new_zeros(n, rows + 3, width // 4)
    for k in (3, 2, 1, 0):
        out[:, k : k + rows] += blocks[:, :, k]
    return out


def grid_windows(grid: torch.Tensor) -> torch.Tensor:
    """The first convolution's 4 x 2 windows of (n, 45, 3) grids, (n, 42, 2, 8) contiguous."""
    if _compiled(grid):
        grid = grid.contiguous()
        out = grid.new_empty(grid.shape[0], GRID_SHAPE[0] - 3, GRID_SHAPE[1] - 1, 8)
        window_kernels.grid_windows(grid.numpy(), out.numpy())
        return out
    return unfolded_grid_windows(grid)


def unfolded_grid_windows(grid: torch.Tensor) -> torch.Tensor:
    """`grid_windows` in torch ops (any device)."""
    n = grid.shape[0]
    windows = grid.unfold(1, 4, 1).unfold(2, 2, 1)  # n, 42, 2, 4, 2
    return windows.reshape(n, GRID_SHAPE[0] - 3, GRID_SHAPE[1] - 1, 8)


def _compiled(t: torch.Tensor) -> bool:
    """Whether the compiled window kernels take `t`: float32 on the CPU, outside autograd."""
    return t.device.type == "cpu" and t.dtype == torch.float32 and not t.requires_grad


class _ShiftedRows(torch.autograd.Function):
    """The paper network's conv2 with `kernels="fused"`: h (K x n, 42, 128) -> (K, n x 39, 64).

    Output row r is bias + sum over j of h[r + j] W_j, W_j the kernel's row j (64 x 128). One
    batched product gives every h row times all four W_j, (K, n x 42, 256); the output adds
    its four 64-wide blocks shifted by j rows. The backward places the output's gradient the
    same way (a (n, 42, 4, 64) tensor, zero where a shifted row falls outside) and takes two
    products with it. Same FLOPs (x 42/39) as the window product, no 6.4 MB (K = 5) window
    tensor or its scatter-add backward."""

    @staticmethod
    def forward(ctx, h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        agents, kb, rows = weight.shape[0], h.shape[0], h.shape[1] - 3
        n = kb // agents
        kernel_rows = weight.view(agents, 64, 4, 128).transpose(1, 2).reshape(agents, 256, 128)
        each = torch.bmm(h.view(agents, n * (rows + 3), 128), kernel_rows.transpose(1, 2))
        each = each.view(agents, n, rows + 3, 4, 64)
        out = torch.add(each[:, :, 0:rows, 0], bias.view(agents, 1, 1, 64))
        for j in (1, 2, 3):
            out += each[:, :, j : j + rows, j]
        ctx.save_for_backward(h, kernel_rows)
        return out.view(agents, n * rows, 64)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        h, kernel_rows = ctx.saved_tensors
        agents, kb, rows = kernel_rows.shape[0], h.shape[0], h.shape[1] - 3
        n = kb // agents
        placed = grad.new_zeros(agents, n, rows + 3, 4, 64)
        out_grad = grad.view(agents, n, rows, 64)
        for j in range(4):
            placed[:, :, j : j + rows, j] = out_grad
        placed = placed.view(agents, n * (rows + 3), 256)
        grad_h = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            grad_h = torch.bmm(placed, kernel_rows).view(kb, rows + 3, 128)
        if ctx.needs_input_grad[1]:
            per_row = torch.bmm(placed.transpose(1, 2), h.view(agents, n * (rows + 3), 128))
            grad_weight = per_row.view(agents, 4, 64, 128).transpose(1, 2).reshape(agents, 64, 512)
        if ctx.needs_input_grad[2]:
            grad_bias = grad.sum(1)
        return grad_h, grad_weight, grad_bias


def _linear(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    into: torch.Tensor | None = None,
    own_layout: bool = True,
) -> torch.Tensor:
    """x (K, M, in) times each agent's weight (K, out, in), plus its bias (K, out). With
    gradients on and `own_layout`, `_Linear` (the weight's gradient in its own layout); `into`
    (K, out, in) is then where that gradient is written (a view of the flat gradient buffer),
    if given. Without `own_layout`, autograd's."""
    if own_layout and torch.is_grad_enabled() and not torch.is_autocast_enabled(x.device.type):
        return _Linear.apply(x, weight, bias, into)
    return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))


class _Linear(torch.autograd.Function):
    """`_linear` with gradients, whose weight gradient comes out in the weight's own layout.

    The forward, the bias's gradient and (for M > 1 rows per agent) the input's gradient are
    autograd's for `torch.baddbmm` call for call. For the weight autograd computes x^T g,
    (K, in, out), and hands back its transpose, a strided view that costs a transposing copy
    into the flat gradient (7.7 MB for the Keras network's head.0, 0.13 MB for the paper's
    conv2 at K = 5); here it is g^T x, (K, out, in), written straight into `into` where given
    (no copy at all). MKL's product in that orientation is also the faster one for the paper's
    conv2 (64 x 624 x 512 per agent at batch 16) in back-to-back update rounds (~4% off one at
    K = 1 and 5, 2026-12-25, an AMD EPYC), though not measurably in whole training runs (0.98x
    the update's CPU at K = 5, 0.99x at K = 1: README, Speed). Each element is the
    same sum of the same M products either way, and MKL gives the same bits (zeros' signs
    aside, which Adam cannot see) for every layer but conv.0, whose 8 inputs take another of
    MKL's kernels in one orientation (every element rounded otherwise), so conv.0 stays
    autograd's. That is MKL's behaviour, measured, not a law: tests/test_agents_update_bits.py
    checks every layer's shapes against autograd bitwise, into a buffer and not, and
    tests/test_semantics.py the learner's golden digest per CPU kind (MKL runs other kernels
    on Intel CPUs than on AMD ones).

    With one row per agent (M = 1: the published code's single-transition steps) the input's
    gradient g W is one (1, out) x (out, in) product per agent, as a K = 1 call: one batched
    call over K agents rounded differently from K = 1 at the Keras network's head.0 (256 x
    7,506, on an AMD EPYC), so a seed's run depended on K."""

    @staticmethod
    def forward(ctx, x, weight, bias, into):
        ctx.save_for_backward(x, weight)
        ctx.into = into
        return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        grad_x = None
        if ctx.needs_input_grad[0] and grad.shape[1] == 1:  # each agent's own: as alone (K = 1)
            grad_x = torch.cat([grad[a : a + 1].bmm(weight[a : a + 1]) for a in range(len(grad))])
        elif ctx.needs_input_grad[0]:
            grad_x = grad.bmm(weight)
        grad_weight = None
        if ctx.needs_input_grad[1]:
            grad_weight = torch.bmm(grad.transpose(1, 2), x, out=ctx.into)
        grad_bias = grad.squeeze(1) if grad.shape[1] == 1 else grad.sum(1)
        return grad_x, grad_weight, grad_bias, None


def stacked_forward(
    p: dict[str, torch.Tensor],
    grid: torch.Tensor,
    ego: torch.Tensor,
    network="paper",
    grads_into: dict[str, torch.Tensor] | None = None,
    kernels: str = "reference",
):
    """Q-values (K, B, 3) of K agents' networks, agent k on its own batch grid[k], ego[k].

    `p` maps the layout's names to tensors with a leading agent dimension K; `grads_into` may
    name where a head weight's gradient goes (see `_linear`); `kernels` is one of KERNELS.
    """
    into = grads_into or {}
    k, b = grid.shape[:2]
    rows = GRID_SHAPE[0]
    windows = grid_windows(grid.reshape(k * b, *GRID_SHAPE))  # kb, 42, 2, 8
    # conv.0 keeps autograd's x^T g: for its 8 inputs MKL's g^T x rounds otherwise (`_Linear`)
    h = F.relu(
        _linear(windows.view(k, b * (rows - 3) * 2, 8), *_pair(p, "conv.0"), own_layout=False)
    )
    if network == "keras_as_run":  # conv1's (channel, row, column) read as (row, column, channel)
        image = h.view(k * b, rows - 3, 2, 64).permute(0, 3, 1, 2)  # kb, 64, 42, 2
        windows = image.unfold(1, 4, 1).unfold(2, 2, 1)  # kb, 61, 41, 2, 4, 2
        h = windows.reshape(k, b * KERAS_IMAGE[0] * KERAS_IMAGE[1], 16)
        h = F.relu(_linear(h, *_layer(p, "conv.2", into)))
        h = F.relu(_linear(h, *_layer(p, "conv.4", into)))  # k, b*61*41, 3
        h = h.reshape(k, b, KERAS_CONV_OUT)  # channels_last flatten: (row, column, channel)
    else:
        h = h.reshape(k * b, rows - 3, 128)
        if kernels == "fused":
            h = F.relu(_ShiftedRows.apply(h, *_pair(p, "conv.2")))
        else:
            h = _RowWindows.apply(h).view(k, b * (rows - 6), 512)
            h = F.relu(_linear(h, *_layer(p, "conv.2", into)))
        h = F.relu(_linear(h, *_layer(p, "conv.4", into)))  # k, b*39, 3
        h = h.reshape(k, b, rows - 6, 3).transpose(2, 3).reshape(k, b, CONV_OUT)  # channel-major
    h = F.relu(_linear(_joined(h, ego), *_layer(p, "head.0", into)))
    h = F.relu(_linear(h, *_layer(p, "head.2", into)))
    return _linear(h, *_layer(p, "head.4", into))


def _joined(h: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
    """The convolutions' features and the ego vector side by side, (K, B, n + 3), every row
    starting on a 64-byte boundary (a row stride of whole `ALIGN`s), for the reason of `ALIGN`:
    agent k's rows start at the same alignment whatever k and K are."""
    width = h.shape[-1] + ego.shape[-1]
    return F.pad(torch.cat([h, ego], dim=-1), (0, _up(width, ALIGN) - width))[..., :width]


def _pair(p: dict[str, torch.Tensor], layer: str) -> tuple[torch.Tensor, torch.Tensor]:
    return p[f"{layer}.weight"], p[f"{layer}.bias"]


def _layer(p: dict[str, torch.Tensor], layer: str, into: dict[str, torch.Tensor]) -> tuple:
    """`_linear`'s weight, bias and where its weight's gradient goes (None: a new tensor)."""
    return *_pair(p, layer), into.get(f"{layer}.weight")


def parameters(network: str = "paper") -> int:
    return sum(math.prod(shape) for _, shape in layout(network))


PARAMETERS = parameters("paper")
# Floats between the starts of the flat layout's parameters: every parameter of every agent
# starts on a 64-byte boundary, as a tensor of its own does (torch's CPU allocator aligns to 64
# bytes). MKL's matrix-vector kernels (one row: acting, the published code's single-transition
# steps) round differently at other alignments on some CPUs (seen on an AMD EPYC, not on the
# Intel Xeon of the reference run): packed end to end, an agent's bits depended on its place
# among the K and differed from its own module's (tests/test_agents_network.py).
ALIGN = 16
# Each agent's row is a multiple of 2 x ALIGN floats (torch's CPU vector loops take 2 x 16
# floats at a time with AVX-512), so no row ends inside a vector step of the next.
ROW_ALIGN = 2 * ALIGN


def native_bfloat16(device: str = "cpu") -> bool:
    """Whether `device` multiplies bfloat16 matrices in hardware (a CPU's AVX-512 BF16 or AMX
    units, as oneDNN reports them). Without them torch emulates bfloat16, and
    `precision=bfloat16` runs several times slower than float32 instead of faster."""
    if torch.device(device).type == "cuda":
        return torch.cuda.is_bf16_supported()
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def precision_warning(precision: str, device: str = "cpu") -> str | None:
    """The one line to print before training in `precision` on `device`, or None."""
    if precision != "bfloat16" or native_bfloat16(device):
        return None
    return (
        f"agent.precision=bfloat16 on a {device} without native bfloat16 units: torch emulates"
        " them, so this trains several times slower than float32"
    )


def _up(n: int, to: int) -> int:
    return -(-n // to) * to


def slots(network: str = "paper") -> tuple[tuple[str, tuple[int, ...], int], ...]:
    """Each parameter's name, stacked shape and offset in an agent's row of the flat layout."""
    out, offset = [], 0
    for name, shape in layout(network):
        out.append((name, shape, offset))
        offset = _up(offset + math.prod(shape), ALIGN)
    return tuple(out)


def row_width(network: str = "paper") -> int:
    """Floats per agent in the flat layout: the parameters and the padding between them."""
    name, shape, offset = slots(network)[-1]
    return _up(offset + math.prod(shape), ROW_ALIGN)


def packed(row: torch.Tensor, network: str = "paper") -> torch.Tensor:
    """An agent's row of the flat layout without its padding: the P parameters end to end, in
    the layout's order (the checkpoint format, unchanged by the padding)."""
    return torch.cat([row[o : o + math.prod(shape)] for _, shape, o in slots(network)])


def unpacked(values: torch.Tensor, network: str = "paper") -> torch.Tensor:
    """`packed`'s inverse: a row of the flat layout, zeros in its padding."""
    row = values.new_zeros(row_width(network))
    start = 0
    for _, shape, o in slots(network):
        size = math.prod(shape)
        row[o : o + size] = values[start : start + size]
        start += size
    return row


# torch copies a transposed matrix block by block from this size on (copy_transpose_valid in
# aten/src/ATen/native/Copy.cpp: 360 x 360 elements).
_BLOCKED_COPY = 360 * 360


def _blocked_copy(grad: torch.Tensor) -> bool:
    """A transposed (K, out, in) weight gradient large enough for torch's blocked transpose."""
    return (
        grad.dim() == 3 and grad.stride(1) == 1 and grad.shape[1] * grad.shape[2] >= _BLOCKED_COPY
    )


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """The same elements of the same memory."""
    return a.data_ptr() == b.data_ptr() and a.shape == b.shape and a.stride() == b.stride()


class StackedQNet:
    """The parameters of K networks as one flat (K, row_width) tensor, with named views.

    One flat tensor lets the optimizer treat all parameters of all agents in a few operations;
    the views are leaves that autograd differentiates. The padding between parameters (`ALIGN`)
    is zero and stays zero: its gradient is zero, so Adam never moves it.
    """

    def __init__(
        self,
        flat: torch.Tensor,
        requires_grad: bool = True,
        network="paper",
        precision: str = "float32",
        kernels: str = "reference",
    ) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision {precision!r} is not one of {PRECISIONS}")
        if kernels not in KERNELS:
            raise ValueError(f"kernels {kernels!r} is not one of {KERNELS}")
        self.flat, self.network, self.requires_grad = flat, network, requires_grad
        self.precision, self.kernels = precision, kernels
        self._grad: torch.Tensor | None = None  # the gradient buffer (flat_grad)
        self._views: list[torch.Tensor] = []
        self.params: dict[str, torch.Tensor] = {}
        if flat.shape[1] != row_width(network):
            raise ValueError(f"flat rows of {flat.shape[1]}, not {row_width(network)}")
        for name, shape, offset in slots(network):
            view = flat[:, offset : offset + math.prod(shape)].view(flat.shape[0], *shape)
            self.params[name] = view.requires_grad_(requires_grad)

    @classmethod
    def from_nets(
        cls,
        nets: list[LaneChangeQNet],
        requires_grad: bool = True,
        device="cpu",
        precision: str = "float32",
        kernels: str = "reference",
    ) -> StackedQNet:
        network = nets[0].network
        with torch.no_grad():
            rows = [
                unpacked(torch.cat([v.reshape(-1) for v in stacked_params(net).values()]), network)
                for net in nets
            ]
        return cls(torch.stack(rows).to(device), requires_grad, network, precision, kernels)

    def flat_grad(self, grads: list[torch.Tensor]) -> torch.Tensor:
        """The gradients of `params` (in their order) as one (K, row_width) tensor in the flat
        layout: this network's gradient buffer, overwritten by the next backward pass and call
        (each gradient bit for bit as autograd gave it; zeros in the padding).

        A weight's gradient taken through `_Linear` is already in the buffer (written there,
        see `__call__`). Any other weight's comes out of autograd's batched matrix product
        transposed, (K, out, in) with strides (., 1, out); reshaping a large one copies it
        element by element (~15 ms for the Keras network's 1.92M-weight head.0), so a large
        one is copied as K matrices, with torch's blocked transpose (~4 ms)."""
        views = self._grad_views()
        done = [_same(g, view) for g, view in zip(grads, views, strict=True)]
        for g, view, there in zip(grads, views, done, strict=True):
            if there:
                continue
            if _blocked_copy(g):
                for agent in range(g.shape[0]):
                    view[agent].copy_(g[agent])
            else:
                view.copy_(g)
        return self._grad

    def _grad_views(self) -> list[torch.Tensor]:
        """The gradient buffer (allocated on first use) as one view per parameter."""
        if self._grad is None:
            self._grad = torch.zeros_like(self.flat, requires_grad=False)
            self._views = []
            for _, shape, offset in slots(self.network):
                view = self._grad[:, offset : offset + math.prod(shape)].view(self.agents, *shape)
                self._views.append(view)
        return self._views

    @property
    def agents(self) -> int:
        return self.flat.shape[0]

    def __call__(self, grid: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        """Q-values (K, B, 3) in float32. With precision bfloat16 the matrix products run under
        torch's autocast (bf16 inputs, float32 accumulation inside the kernel; autograd casts
        the gradients back to the float32 parameters); each agent's slice is still its own."""
        if self.precision == "bfloat16":
            with torch.autocast(self.flat.device.type, dtype=torch.bfloat16):
                q = stacked_forward(self.params, grid, ego, self.network)
            return q.float()
        into = None
        if self.requires_grad and torch.is_grad_enabled():
            names = [name for name, _ in layout(self.network)]
            into = dict(zip(names, self._grad_views(), strict=True))
        return stacked_forward(self.params, grid, ego, self.network, into, self.kernels)

    def copy_from(self, other: StackedQNet, agents: torch.Tensor) -> None:
        """Copy the parameters of the agents where `agents` (K,) is True from `other`."""
        with torch.no_grad():
            self.flat[agents] = other.flat[agents]

    def to_net(self, agent: int) -> LaneChangeQNet:
        """Agent `agent`'s network as a LaneChangeQNet (for the greedy policy and checkpoints)."""
        net = LaneChangeQNet(self.network)
        with torch.no_grad():
            for name, param in net.named_parameters():
                param.copy_(_from_stacked(name, self.params[name][agent], param, self.network))
        return net

    def load_net(self, agent: int, net: LaneChangeQNet) -> None:
        with torch.no_grad():
            for name, value in stacked_params(net).items():
                self.params[name][agent] = value


def make_actor(net: LaneChangeQNet | None = None, network: str = "paper") -> QValueActor:
    """Greedy Q-value actor reading the env's `grid` and `ego` observation keys."""
    return QValueActor(
        net if net is not None else LaneChangeQNet(network),
        in_keys=["grid", "ego"],
        spec=Categorical(N_ACTIONS),
    )
